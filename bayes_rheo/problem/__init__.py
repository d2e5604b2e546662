"""A model spec on a set of datasets: the fit's problem, resolved once.

:func:`resolve` checks the datasets against each other and works out, once, what
every later stage asks of the pair (datasets, spec): each inner wall's regime, the
boundary modes, the rings and the fused kernel's layout, the particle types and the
group design. The model (:mod:`bayes_rheo.inference`), the post-processing and the
analyses take the resulting :class:`FitProblem`. The observation model
(:mod:`.observation`, numpy only) says what each measurement is a noisy reading of;
:mod:`.operating` where a new run in a fitted cell settles and the law its inner wall
follows, for the design and the simulator alike.

Layer: above the forward model and the file formats, below inference and analysis;
never PyMC, PyTensor or nutpie.
"""

from bayes_rheo.problem.resolved import FitProblem, GroupDesign, resolve

__all__ = ["FitProblem", "GroupDesign", "resolve"]
