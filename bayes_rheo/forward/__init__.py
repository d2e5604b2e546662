"""The forward model (numpy, scipy, numba; never PyMC, PyTensor or nutpie).

Constitutive laws, grid, scheme and solve (:mod:`.physics`), the fused likelihood
kernel (:mod:`.kernel`) and the names of a flow's ten parameters (:mod:`.params`).
It imports nothing else of bayes_rheo: the data formats and the observation model
sit above it (:mod:`bayes_rheo.io`, :mod:`bayes_rheo.problem`).
"""
