"""The reference forward model's solve: a tridiagonal solve as a PyTensor Op (tests only).

`TridiagonalSolve` solves ``A x = b`` for a tridiagonal ``A`` given by its three
diagonals, with the Thomas algorithm (O(M), no pivoting: meant for the diagonally
dominant M-matrices of the fluidity discretisation). Its gradient is one more
tridiagonal solve with the transposed matrix (the adjoint system), so no dense matrix
is ever formed. A numba implementation is registered with PyTensor's numba backend,
so graphs compiled with ``mode="NUMBA"`` (the default in PyTensor 3) or sampled by
nutpie run the kernel natively instead of falling back to object mode. The C backend
(``mode="CVM"``) and the python linker (``mode="FAST_COMPILE"``) use `perform`.

Convention (the same as `bayes_rheo.forward.numerov.solve_tridiagonal`): row ``i`` of ``A``
reads ``lower[i] x[i-1] + diag[i] x[i] + upper[i] x[i+1] = rhs[i]``; ``lower[0]``
and ``upper[M-1]`` are unused.

A singular pivot or a non-finite input gives an all-NaN solution instead of an
exception, so that a sampler rejects the point rather than crashing.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import numpy as np
import pytensor.tensor as pt
from pytensor.gradient import DisconnectedType
from pytensor.graph.basic import Apply, Variable
from pytensor.graph.op import Op
from pytensor.link.numba.dispatch.basic import (
    numba_njit,
    register_funcify_default_op_cache_key,
)
from pytensor.tensor.variable import TensorVariable

from bayes_rheo.forward.kernel import source_version

__all__ = ["TridiagonalSolve", "adjoint_solve", "tridiagonal_solve", "tridiagonal_solve_op"]


def _thomas_kernel(
    lower: np.ndarray, diag: np.ndarray, upper: np.ndarray, rhs: np.ndarray
) -> np.ndarray:
    """Thomas algorithm, written for numba (it also runs, slowly, as plain python).

    Parameters
    ----------
    lower, diag, upper, rhs : ndarray, shape (M,)
        Diagonals (``lower[0]`` and ``upper[M-1]`` unused) and right-hand side.

    Returns
    -------
    ndarray, shape (M,)
        The solution, or all NaN if a pivot is zero or the result is not finite.
    """
    n = diag.shape[0]
    if lower.shape[0] != n or upper.shape[0] != n or rhs.shape[0] != n:
        raise ValueError("tridiagonal_solve: lower, diag, upper and rhs must have equal length")
    x = np.empty(n, dtype=np.float64)
    if n == 0:
        return x
    # Forward sweep: x holds the modified rhs, cp the modified super-diagonal.
    cp = np.empty(n, dtype=np.float64)
    pivot = diag[0]
    if pivot == 0.0 or not np.isfinite(pivot):
        x[:] = np.nan
        return x
    cp[0] = upper[0] / pivot
    x[0] = rhs[0] / pivot
    for i in range(1, n):
        pivot = diag[i] - lower[i] * cp[i - 1]
        if pivot == 0.0 or not np.isfinite(pivot):  # non-finite lower/diag/upper lands here
            x[:] = np.nan
            return x
        cp[i] = upper[i] / pivot
        x[i] = (rhs[i] - lower[i] * x[i - 1]) / pivot
    # Back substitution (cp[n-1], i.e. upper[n-1], is never used).
    for i in range(n - 2, -1, -1):
        x[i] -= cp[i] * x[i + 1]
    for i in range(n):
        if not np.isfinite(x[i]):
            x[:] = np.nan
            return x
    return x


def _thomas_python(
    lower: np.ndarray, diag: np.ndarray, upper: np.ndarray, rhs: np.ndarray
) -> np.ndarray:
    """Pure-python Thomas algorithm on python floats (the `perform` implementation).

    Independent of numba, so the python and numba backends check each other.

    Parameters
    ----------
    lower, diag, upper, rhs : ndarray, shape (M,)
        Diagonals (``lower[0]`` and ``upper[M-1]`` unused) and right-hand side.

    Returns
    -------
    ndarray, shape (M,)
        The solution, or all NaN if a pivot is zero or the result is not finite.
    """
    n = diag.shape[0]
    if lower.shape[0] != n or upper.shape[0] != n or rhs.shape[0] != n:
        raise ValueError("tridiagonal_solve: lower, diag, upper and rhs must have equal length")
    if n == 0:
        return np.empty(0, dtype=np.float64)
    a, b, c, d = (np.asarray(v, dtype=np.float64).tolist() for v in (lower, diag, upper, rhs))
    nan = np.full(n, np.nan)
    cp = [0.0] * n
    x = [0.0] * n
    with np.errstate(all="ignore"):
        pivot = b[0]
        if pivot == 0.0 or not math.isfinite(pivot):
            return nan
        cp[0] = c[0] / pivot
        x[0] = d[0] / pivot
        for i in range(1, n):
            pivot = b[i] - a[i] * cp[i - 1]
            if pivot == 0.0 or not math.isfinite(pivot):
                return nan
            cp[i] = c[i] / pivot
            x[i] = (d[i] - a[i] * x[i - 1]) / pivot
        for i in range(n - 2, -1, -1):
            x[i] -= cp[i] * x[i + 1]
        out = np.array(x, dtype=np.float64)
    if not np.all(np.isfinite(out)):
        return nan
    return out


def _as_float64_vector(value: object, name: str) -> TensorVariable:
    """Convert to a symbolic 1-D float64 tensor (casting, e.g. float32 or int, if needed)."""
    var = pt.as_tensor_variable(value)
    if var.type.ndim != 1:
        raise ValueError(f"tridiagonal_solve: {name} must be a vector, got ndim={var.type.ndim}")
    if var.type.dtype != "float64":
        var = pt.cast(var, "float64")
    return var


class TridiagonalSolve(Op):
    """Solve a tridiagonal linear system with the Thomas algorithm.

    Inputs are four float64 vectors of equal length ``M``: ``lower`` (``lower[i]``
    multiplies ``x[i-1]`` in row ``i``; ``lower[0]`` unused), ``diag``, ``upper``
    (``upper[i]`` multiplies ``x[i+1]``; ``upper[M-1]`` unused) and ``rhs``. The
    output is the solution ``x`` (float64, length ``M``), or all NaN if a pivot
    vanishes or the solution is not finite.

    No pivoting is done: the matrix should be diagonally dominant (or otherwise
    have an LU factorisation without row exchanges).

    The pullback solves the adjoint system ``A^T lam = gx`` with this same Op and
    returns ``(-lam[i] x[i-1], -lam x, -lam[i] x[i+1], lam)``; the pushforward
    solves ``A dx = drhs - dA x``. Both are O(M) and differentiable again.

    Examples
    --------
    >>> import numpy as np
    >>> x = tridiagonal_solve(
    ...     np.array([0.0, -1.0, -1.0]),
    ...     np.array([2.0, 2.0, 2.0]),
    ...     np.array([-1.0, -1.0, 0.0]),
    ...     np.array([1.0, 0.0, 1.0]),
    ... )
    >>> x.eval(mode="FAST_COMPILE")
    array([1., 1., 1.])
    """

    __props__ = ()

    def make_node(self, lower: object, diag: object, upper: object, rhs: object) -> Apply:
        """Build the Apply node, casting inputs to float64 vectors.

        Parameters
        ----------
        lower, diag, upper, rhs : TensorLike
            1-D inputs of equal length.

        Returns
        -------
        Apply
            Node with one float64 vector output.
        """
        names = ("lower", "diag", "upper", "rhs")
        inputs = [
            _as_float64_vector(v, name)
            for v, name in zip((lower, diag, upper, rhs), names, strict=True)
        ]
        static = {inp.type.shape[0] for inp in inputs} - {None}
        if len(static) > 1:
            raise ValueError(f"tridiagonal_solve: inputs have different lengths {sorted(static)}")
        length = static.pop() if static else None
        return Apply(self, inputs, [pt.vector(dtype="float64", shape=(length,))])

    def perform(
        self,
        node: Apply,
        inputs: Sequence[np.ndarray],
        output_storage: list[list[np.ndarray | None]],
    ) -> None:
        """Solve with the pure-python Thomas algorithm (python and C backends).

        Parameters
        ----------
        node : Apply
            The node being computed.
        inputs : sequence of ndarray
            ``lower, diag, upper, rhs``.
        output_storage : list
            ``output_storage[0][0]`` receives the solution.
        """
        lower, diag, upper, rhs = inputs
        output_storage[0][0] = _thomas_python(lower, diag, upper, rhs)

    def infer_shape(self, node: Apply, shapes: Sequence[tuple]) -> list[tuple]:
        """Return the output shape: that of ``diag``.

        Parameters
        ----------
        node : Apply
            The node.
        shapes : sequence of tuple
            Symbolic shapes of the inputs.

        Returns
        -------
        list of tuple
            ``[shapes[1]]``.
        """
        return [shapes[1]]

    def pullback(
        self,
        inputs: Sequence[Variable],
        outputs: Sequence[Variable],
        cotangents: Sequence[Variable],
    ) -> list[Variable]:
        """Vector-Jacobian product by one adjoint (transposed) tridiagonal solve.

        Parameters
        ----------
        inputs : sequence of Variable
            ``lower, diag, upper, rhs``.
        outputs : sequence of Variable
            ``[x]``.
        cotangents : sequence of Variable
            ``[gx]``, the gradient with respect to ``x``.

        Returns
        -------
        list of Variable
            Gradients with respect to ``lower, diag, upper, rhs``.
        """
        lower, diag, upper, _rhs = inputs
        (x,) = outputs
        (gx,) = cotangents
        lam = adjoint_solve(lower, diag, upper, gx)
        grad_lower = pt.set_subtensor(pt.zeros_like(lower)[1:], -lam[1:] * x[:-1])
        grad_upper = pt.set_subtensor(pt.zeros_like(upper)[:-1], -lam[:-1] * x[1:])
        return [grad_lower, -lam * x, grad_upper, lam]

    def pushforward(
        self,
        inputs: Sequence[Variable],
        outputs: Sequence[Variable],
        tangents: Sequence[Variable],
    ) -> list[Variable]:
        """Jacobian-vector product: solve ``A dx = drhs - dA x``.

        Parameters
        ----------
        inputs : sequence of Variable
            ``lower, diag, upper, rhs``.
        outputs : sequence of Variable
            ``[x]``.
        tangents : sequence of Variable
            Tangents of the four inputs (``DisconnectedType`` for unused ones).

        Returns
        -------
        list of Variable
            ``[dx]``.
        """
        lower, diag, upper, _rhs = inputs
        (x,) = outputs
        dlower, ddiag, dupper, drhs = (
            None if isinstance(t.type, DisconnectedType) else t for t in tangents
        )
        residual = pt.zeros_like(x) if drhs is None else drhs
        if ddiag is not None:
            residual = residual - ddiag * x
        if dlower is not None:
            residual = pt.inc_subtensor(residual[1:], -dlower[1:] * x[:-1])
        if dupper is not None:
            residual = pt.inc_subtensor(residual[:-1], -dupper[:-1] * x[1:])
        return [self(lower, diag, upper, residual)]


tridiagonal_solve_op = TridiagonalSolve()


def tridiagonal_solve(lower: object, diag: object, upper: object, rhs: object) -> TensorVariable:
    """Symbolic solution of a tridiagonal system ``A x = rhs``.

    Parameters
    ----------
    lower : TensorLike, shape (M,)
        Sub-diagonal: ``lower[i]`` multiplies ``x[i-1]`` in row ``i`` (``lower[0]`` unused).
    diag : TensorLike, shape (M,)
        Diagonal.
    upper : TensorLike, shape (M,)
        Super-diagonal: ``upper[i]`` multiplies ``x[i+1]`` (``upper[M-1]`` unused).
    rhs : TensorLike, shape (M,)
        Right-hand side.

    Returns
    -------
    TensorVariable
        The float64 solution ``x`` of shape (M,); all NaN for a singular pivot or
        non-finite values.
    """
    return tridiagonal_solve_op(lower, diag, upper, rhs)


def adjoint_solve(lower: object, diag: object, upper: object, rhs: object) -> TensorVariable:
    """Symbolic solution of the transposed system ``A^T y = rhs``.

    ``A^T`` is tridiagonal with sub-diagonal ``upper[i-1]`` and super-diagonal
    ``lower[i+1]``, so this is `tridiagonal_solve` on rearranged diagonals.

    Parameters
    ----------
    lower, diag, upper : TensorLike, shape (M,)
        Diagonals of ``A`` in the `tridiagonal_solve` convention.
    rhs : TensorLike, shape (M,)
        Right-hand side.

    Returns
    -------
    TensorVariable
        The solution ``y`` of shape (M,).
    """
    lower = _as_float64_vector(lower, "lower")
    upper = _as_float64_vector(upper, "upper")
    lower_t = pt.set_subtensor(pt.zeros_like(upper)[1:], upper[:-1])
    upper_t = pt.set_subtensor(pt.zeros_like(lower)[:-1], lower[1:])
    return tridiagonal_solve_op(lower_t, diag, upper_t, rhs)


# --------------------------------------------------------------------------------------
# numba backend
# --------------------------------------------------------------------------------------

# fastmath=False, not PyTensor's default (``config.numba__fastmath``): with its
# "reassoc" + "nsz" flags LLVM folds ``np.isfinite(diag[i] - lower[i] * cp[i-1])`` to
# True, so an infinite pivot would go undetected. error_model="numpy": float division
# never raises (the pivots are checked anyway).
_thomas_numba = numba_njit(_thomas_kernel, fastmath=False, error_model="numpy")


_CACHE_SALT = source_version(__file__)


@register_funcify_default_op_cache_key(TridiagonalSolve)
def _numba_funcify_tridiagonal_solve(
    op: TridiagonalSolve, node: Apply | None = None, **kwargs: object
) -> tuple[Callable, int]:
    """Numba implementation of `TridiagonalSolve` (returns ``(func, cache_salt)``)."""
    kernel = _thomas_numba

    @numba_njit(fastmath=False)
    def tridiagonal_solve_numba(lower, diag, upper, rhs):
        return kernel(lower, diag, upper, rhs)

    return tridiagonal_solve_numba, _CACHE_SALT
