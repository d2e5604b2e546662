"""The fused likelihood kernel as a PyTensor Op, with its Jacobian as the gradient.

:class:`LogSpeedBatch` wraps :func:`bayes_rheo.forward.kernel.log_speed_batch`: ``log v`` at
every ring of every dataset and its Jacobian with respect to the flow parameters
(:data:`bayes_rheo.forward.kernel.PARAMS`) in one call. A numba implementation is
registered with PyTensor's numba backend, so nutpie runs the kernel natively; the
gradient contracts the Jacobian with the cotangent, adding no second solve to the graph.
"""

from __future__ import annotations

from collections.abc import Callable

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

from bayes_rheo.forward.kernel import NPAR, source_version

__all__ = ["LogSpeedBatch", "log_speed_batch_op"]


def _as_float64_vector(value: object, name: str) -> TensorVariable:
    """Convert to a symbolic 1-D float64 tensor (casting, e.g. float32 or int, if needed)."""
    var = pt.as_tensor_variable(value)
    if var.type.ndim != 1:
        raise ValueError(f"log_speed_batch: {name} must be a vector, got ndim={var.type.ndim}")
    if var.type.dtype != "float64":
        var = pt.cast(var, "float64")
    return var


_CACHE_SALT = source_version(__file__)


# --------------------------------------------------------------------------------------
# The fused likelihood kernel as one Op
# --------------------------------------------------------------------------------------


class LogSpeedBatch(Op):
    """``log v`` at the rings of every dataset, and its Jacobian, in one kernel call.

    Inputs: ``params`` (D, NPAR) float64 (columns :data:`bayes_rheo.forward.kernel.PARAMS`,
    ``NPAR`` of them), ``layout`` (D, 8) float64, ``offsets`` (D + 1,) int64 and ``r_eval``
    (M,) float64, as in :func:`bayes_rheo.forward.kernel.log_speed_batch`. Outputs:
    ``logv`` (M,) and ``jac`` (M, NPAR). Only ``params`` is differentiable; its gradient
    is the Jacobian contracted with the cotangent of ``logv`` ring by ring and summed per
    dataset, so taking the gradient adds no second solve to the graph.
    """

    __props__ = ()

    def make_node(self, params, layout, offsets, r_eval) -> Apply:
        """Build the node (casting float inputs to float64, ``offsets`` to int64)."""
        params = pt.as_tensor_variable(params)
        layout = pt.as_tensor_variable(layout)
        offsets = pt.as_tensor_variable(offsets)
        r_eval = _as_float64_vector(r_eval, "r_eval")
        if params.type.ndim != 2 or layout.type.ndim != 2 or offsets.type.ndim != 1:
            raise ValueError(
                "log_speed_batch: params and layout must be matrices, offsets a vector"
            )
        params = pt.cast(params, "float64") if params.type.dtype != "float64" else params
        layout = pt.cast(layout, "float64") if layout.type.dtype != "float64" else layout
        offsets = pt.cast(offsets, "int64") if offsets.type.dtype != "int64" else offsets
        m = r_eval.type.shape[0]
        outputs = [
            pt.vector(dtype="float64", shape=(m,)),
            pt.matrix(dtype="float64", shape=(m, NPAR)),
        ]
        return Apply(self, [params, layout, offsets, r_eval], outputs)

    def perform(self, node, inputs, output_storage) -> None:
        """Run the kernel (the numba function called from python)."""
        from bayes_rheo.forward.kernel import log_speed_batch

        params, layout, offsets, r_eval = inputs
        logv, jac = log_speed_batch(
            np.ascontiguousarray(params), np.ascontiguousarray(layout), offsets, r_eval
        )
        output_storage[0][0] = logv
        output_storage[1][0] = jac

    def infer_shape(self, node, shapes) -> list[tuple]:
        """Return ``[(M,), (M, NPAR)]``."""
        (m,) = shapes[3]
        return [(m,), (m, NPAR)]

    def connection_pattern(self, node) -> list[list[bool]]:
        """Only ``params`` is connected to the outputs."""
        return [[True, True], [False, False], [False, False], [False, False]]

    def pullback(self, inputs, outputs, cotangents) -> list[Variable]:
        """``d logp / d params[k] = sum over dataset k's rings of g_logv[i] jac[i, :]``."""
        from pytensor.gradient import disconnected_type, grad_not_implemented

        params, _layout, offsets, _r = inputs
        _logv, jac = outputs
        g_logv, g_jac = cotangents
        if not isinstance(g_jac.type, DisconnectedType):
            return [grad_not_implemented(self, 0, params)] + [disconnected_type()] * 3
        counts = offsets[1:] - offsets[:-1]
        ring_dataset = pt.repeat(pt.arange(params.shape[0]), counts)
        grad = pt.zeros_like(params)[ring_dataset].inc(g_logv[:, None] * jac)
        return [grad] + [disconnected_type()] * 3


log_speed_batch_op = LogSpeedBatch()


@register_funcify_default_op_cache_key(LogSpeedBatch)
def _numba_funcify_log_speed_batch(
    op: LogSpeedBatch, node: Apply | None = None, **kwargs: object
) -> tuple[Callable, int]:
    """Numba implementation of `LogSpeedBatch`: the kernel itself."""
    from bayes_rheo.forward.kernel import KERNEL_VERSION, log_speed_batch

    @numba_njit(fastmath=False)
    def log_speed_batch_numba(params, layout, offsets, r_eval):
        return log_speed_batch(params, layout, offsets, r_eval)

    return log_speed_batch_numba, _CACHE_SALT ^ KERNEL_VERSION
