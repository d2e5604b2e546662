"""The forward model (numpy, scipy, numba; never PyMC, PyTensor or nutpie).

Constitutive laws, grid, scheme and solve (:mod:`.physics`), the fused likelihood
kernel (:mod:`.kernel`) and the observation model (:mod:`.observation`).
"""
