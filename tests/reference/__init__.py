"""The reference forward model, for the tests only: a PyTensor graph of the fluidity solve.

:mod:`.graph` builds the same discretisation as the fused kernel out of PyTensor
operations and a tridiagonal-solve Op with an adjoint gradient (:mod:`.tridiagonal`),
so the kernel's values and exact Jacobian can be checked against an independent,
automatically differentiated implementation.
"""
