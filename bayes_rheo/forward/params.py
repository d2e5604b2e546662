"""The ten parameters of one flow in the cell, named once for every layer.

A flow is set by the confining pressure and the stress profile's three parameters
(``P``, ``S0``, ``tau0``, ``r0``), the rheology (``mu_s``, ``A``, ``b``), the two
wall fluidities (``g_i``, ``g_o``) and the exponent ``nu`` of the cooperative length
(1/2, Eq. 7, unless a spec sets it free). :class:`FlowParams` holds one flow's values; its
field order is the column order of the kernel's parameter matrix
(:func:`bayes_rheo.forward.kernel.log_speed_batch`) and of every array built for it.
"""

from __future__ import annotations

from typing import NamedTuple

#: The exponent of the cooperative length in Eq. 7, ``xi = A d / sqrt(|mu - mu_s|)``.
FIXED_EXPONENT = 0.5
#: With the exponent free, the distance from yield is ``sqrt((mu - mu_s)^2 + eps^2)``
#: with this ``eps``: ``|mu - mu_s|^(2 nu)`` has an infinite slope at yield for ``nu <
#: 1/2``, and at every node of the grid that crosses yield the log density would have a
#: cusp the sampler cannot integrate through; smoothed, its slope is at most of order
#: ``eps^(2 nu - 1)``. The cooperative length stays finite at yield, ``A d eps^-nu``
#: (~30 A d at nu = 1/2), over a layer ``eps / |dmu/dr|`` thick (0.15 mm in the flowing
#: data, a fortieth of a grain); a relative change ``nu eps^2 / delta^2`` elsewhere.
YIELD_SMOOTHING = 1e-3


class FlowParams[V](NamedTuple):
    """One flow's parameters in SI units, each a ``V``: a float, an array or a tensor.

    ``FlowParams[float]`` is one flow, ``FlowParams[np.ndarray]`` a flow per draw.

    Attributes
    ----------
    P : confining pressure [Pa]
    S0, tau0, r0 : the stress profile's wall stress [Pa], its far-field offset [Pa] and
        decay length [m] (:func:`bayes_rheo.forward.physics.shear_stress`)
    mu_s, A, b : static friction coefficient, nonlocal amplitude and slope of mu(I)
    g_i, g_o : fluidity at the inner and outer wall [1/s]
    nu : exponent of the cooperative length, ``xi = A d |mu - mu_s|^-nu`` [-]
    """

    P: V
    S0: V
    tau0: V
    r0: V
    mu_s: V
    A: V
    b: V
    g_i: V
    g_o: V
    nu: V | float = FIXED_EXPONENT


#: Field names of :class:`FlowParams`, in the kernel's column order.
FLOW_PARAMS: tuple[str, ...] = FlowParams._fields
#: The parameters of the stress profile (per dataset, with the pressure).
STRESS_PARAMS: tuple[str, ...] = ("P", "S0", "tau0", "r0")
