"""The reference forward model, for the tests only: a PyTensor graph of the fluidity solve.

:mod:`.graph` builds the same discretisation as the fused kernel out of PyTensor
operations and a tridiagonal-solve Op with an adjoint gradient (:mod:`.tridiagonal`),
so the kernel's values and exact Jacobian can be checked against an independent,
automatically differentiated implementation.
"""

from pytensor.compile.mode import Mode

#: The reference graph evaluated as written: no rewrites, Python implementations. It
#: compiles in about a second where FAST_COMPILE's rewrites take 5-10 s, and it is the
#: more independent check of the kernel (nothing rewritten between the two).
AS_WRITTEN = Mode(linker="py", optimizer=None)
