"""The forward model (numpy, scipy, numba; never PyMC, PyTensor or nutpie).

Constitutive laws and the solve of a flow (:mod:`.physics`), its discretisation: the
radial grid (:mod:`.grid`), the fluidity equation's Numerov scheme (:mod:`.numerov`), the
angular velocity and speed interpolation (:mod:`.speed`); the fused likelihood kernel
(:mod:`.kernel`) and the names of a flow's ten parameters (:mod:`.params`).
It imports nothing else of bayes_rheo: the data formats and the observation model
sit above it (:mod:`bayes_rheo.io`, :mod:`bayes_rheo.problem`).
"""
