"""The model's log density as nutpie's two C callbacks, kept in PyTensor's numba cache.

``nutpie.compile_pymc_model`` wraps PyTensor's numba functions (the log density with
its gradient, and the expansion of a draw into the stored variables) in two
``numba.cfunc``s that read the shared data from a record whose field names are random
on every compile. numba cannot cache such a function, so every process recompiled both
wrappers, and with them the whole log density linked in: 10-15 s of LLVM per model
and process, most of a warm start.

:func:`compile_pymc_model` builds the same :class:`nutpie.compile_pymc.CompiledPyMCModel`
from the same PyTensor functions, with wrappers written as source against a fixed
layout of the shared data (a flat ``uint64`` array: each array's address, then its
shape) and registered in PyTensor's numba cache under a key made of the wrapped
function's own cache key and the wrapper's source. A process that meets a model
compiled before, in any process, loads both wrappers from disk. The machine code is
the same either way, so a seeded fit does not depend on the cache's state.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import threading
import warnings
from collections.abc import Iterable

import numba
import numpy as np
import pymc as pm
from numba.core import cgutils, types
from numba.extending import intrinsic
from nutpie.compile_pymc import (
    CompiledPyMCModel,
    _make_functions,
    _prepare_dims_and_coords,
)
from pymc.initial_point import make_initial_point_fn
from pytensor.link.numba.cache import CACHED_SRC_FUNCTIONS, compile_numba_function_src

__all__ = ["CachedPyMCModel", "compile_pymc_model"]

#: Bumped whenever the generated wrappers change: part of their cache key.
WRAPPER_VERSION = 1

_LOGP_SIG = types.int64(
    types.uint64,
    types.CPointer(types.double),
    types.CPointer(types.double),
    types.CPointer(types.double),
    types.voidptr,
)
_EXPAND_SIG = types.int64(
    types.uint64,
    types.uint64,
    types.CPointer(types.double),
    types.CPointer(types.double),
    types.voidptr,
)


@intrinsic
def _address(typingctx, value):
    """Cast an unsigned integer holding an address to a ``void*``."""

    def codegen(context, builder, signature, args):
        return builder.inttoptr(args[0], cgutils.voidptr_t)

    return types.voidptr(value), codegen


@dataclasses.dataclass(frozen=True)
class _Layout:
    """Where each shared array's address and shape sit in the flat ``uint64`` array."""

    names: tuple[str, ...]
    ndims: tuple[int, ...]
    dtypes: tuple[str, ...]

    @property
    def size(self) -> int:
        return sum(1 + n for n in self.ndims)

    def slot(self, name: str) -> int:
        i = self.names.index(name)
        return sum(1 + n for n in self.ndims[:i])

    def pack(self, arrays: dict[str, np.ndarray]) -> np.ndarray:
        out = np.zeros(max(self.size, 1), dtype=np.uint64)
        for name in self.names:
            value, at = arrays[name], self.slot(name)
            out[at] = value.ctypes.data
            out[at + 1 : at + 1 + value.ndim] = value.shape
        return out

    def unpack_source(self, names: Iterable[str], indent: str) -> tuple[str, list[str]]:
        """Source lines that view the named arrays from ``user_data``, and their names."""
        lines, args = [], []
        for k, name in enumerate(names):
            i, at = self.names.index(name), self.slot(name)
            dims = "".join(f"int(ud[{at + 1 + j}])," for j in range(self.ndims[i]))
            lines.append(
                f"{indent}s{k} = numba.carray(_address(ud[{at}]), ({dims}), np.{self.dtypes[i]})"
            )
            args.append(f"s{k}")
        return "\n".join(lines), args


def _wrapper_source(kind: str, n_dim: int, n_expanded: int, layout: _Layout, shared) -> str:
    unpack, args = layout.unpack_source(shared, " " * 8)
    call = ", ".join(["x", *args])
    head = f"        ud = numba.carray(user_data_, ({max(layout.size, 1)},), np.uint64)\n"
    if kind == "logp":
        return (
            "def logp_wrapper(dim, x_, out_, logp_, user_data_):\n"
            f"    if dim != {n_dim}:\n"
            "        return -1\n"
            "    try:\n"
            f"        x = numba.carray(x_, ({n_dim},))\n"
            f"        out = numba.carray(out_, ({n_dim},))\n"
            "        logp = numba.carray(logp_, ())\n"
            f"{head}{unpack}\n"
            f"        logp_val, grad = inner({call})\n"
            "        logp[()] = logp_val\n"
            "        out[...] = grad\n"
            "        if not np.all(np.isfinite(out)):\n"
            "            return 3\n"
            "        if not np.isfinite(logp_val):\n"
            "            return 4\n"
            "    except Exception:\n"
            "        return 1\n"
            "    return 0\n"
        )
    return (
        "def expand_wrapper(dim, expanded, x_, out_, user_data_):\n"
        f"    if dim != {n_dim}:\n"
        "        return -1\n"
        f"    if expanded != {n_expanded}:\n"
        "        return -1\n"
        "    try:\n"
        f"        x = numba.carray(x_, ({n_dim},))\n"
        f"        out = numba.carray(out_, ({n_expanded},))\n"
        f"{head}{unpack}\n"
        f"        (values,) = inner({call})\n"
        "        out[...] = values\n"
        "    except Exception:\n"
        "        return -2\n"
        "    return 0\n"
    )


def _cfunc(kind, function, n_dim, n_expanded, layout):
    """Compile (or load) one wrapper around a PyTensor-compiled numba function."""
    inner = function.vm.jit_fn
    shared = [v.name for v in function.get_shared()]
    src = _wrapper_source(kind, n_dim, n_expanded, layout, shared)
    inner_key = CACHED_SRC_FUNCTIONS.get(getattr(inner, "py_func", None))
    key = None
    if inner_key is not None:
        text = f"bayes_rheo wrapper {WRAPPER_VERSION}\n{inner_key}\n{src}"
        key = hashlib.sha256(text.encode()).hexdigest()
    name = f"{kind}_wrapper"
    env = globals() | {"inner": inner}  # numba rebuilds a cached env from __name__
    py_func = compile_numba_function_src(src, name, global_env=env, cache_key=key)
    signature = _LOGP_SIG if kind == "logp" else _EXPAND_SIG
    with warnings.catch_warnings():
        # a wrapper around an uncacheable function is compiled in every process
        warnings.filterwarnings("ignore", message="Cannot cache", category=numba.NumbaWarning)
        return numba.cfunc(signature, cache=key is not None)(py_func)


@dataclasses.dataclass(frozen=True)
class CachedPyMCModel(CompiledPyMCModel):
    """nutpie's compiled PyMC model with disk-cached wrappers (:func:`compile_pymc_model`).

    ``shared_data`` is keyed by the shared variables' names and ``user_data`` is the
    flat array of their addresses and shapes; ``with_data`` swaps observations as
    nutpie's does.
    """

    layout: _Layout | None = None

    @property
    def from_cache(self) -> bool:
        """Whether both wrappers were loaded from disk rather than compiled here."""
        funcs = (self.compiled_logp_func, self.compiled_expand_func)
        return all(f.cache_hits > 0 for f in funcs)

    def with_data(self, **updates):
        """Return a copy with the named shared arrays replaced (rank and dtype kept)."""
        shared = dict(self.shared_data)
        for name, value in updates.items():
            if name not in shared:
                raise KeyError(f"Unknown shared variable: {name}")
            old = shared[name]
            new = np.array(value, dtype=old.dtype, order="C", copy=True)
            if new.ndim != old.ndim:
                raise ValueError(f"Shared variable {name} must have rank {old.ndim}")
            new.flags.writeable = False
            shared[name] = new
        return dataclasses.replace(self, shared_data=shared, user_data=self.layout.pack(shared))


def compile_pymc_model(
    model: pm.Model,
    *,
    initial_points: dict | None = None,
    jitter_rvs: set | None = None,
    var_names: Iterable[str] | None = None,
) -> CachedPyMCModel:
    """``nutpie.compile_pymc_model(model, backend="numba", ...)``, with cached wrappers.

    The keywords are nutpie's (initial values from the support point, then
    ``initial_points``; a uniform(-1, 1) jitter on ``jitter_rvs``, all free variables
    if None; ``var_names`` to store).
    """
    if jitter_rvs is None:
        jitter_rvs = set(model.free_RVs)
    initial_point_fn = make_initial_point_fn(
        model=model,
        overrides=initial_points,
        default_strategy="support_point",
        jitter_rvs=jitter_rvs,
        return_transformed=True,
    )
    lock = threading.Lock()  # the chains' threads ask for their starts at once

    @functools.wraps(initial_point_fn)
    def locked_initial_point_fn(*args, **kwargs):
        with lock:
            return initial_point_fn(*args, **kwargs)

    (n_dim, n_expanded, logp_fn, expand_fn, start_fn, shape_info, reparameterized) = (
        _make_functions(
            model,
            mode="NUMBA",
            compute_grad=True,
            join_expanded=True,
            pymc_initial_point_fn=locked_initial_point_fn,
            var_names=var_names,
        )
    )
    variables = {}
    for var in [*logp_fn.get_shared(), *expand_fn.get_shared()]:
        if variables.setdefault(var.name, var) is not var:
            raise ValueError(f"two shared variables of the model are named {var.name!r}")
    shared_data = {}
    for name, var in variables.items():
        value = np.array(var.get_value(), order="C", copy=True)
        value.flags.writeable = False
        shared_data[name] = value
    layout = _Layout(
        names=tuple(variables),
        ndims=tuple(v.ndim for v in shared_data.values()),
        dtypes=tuple(str(v.dtype) for v in shared_data.values()),
    )
    logp_c = _cfunc("logp", logp_fn, n_dim, n_expanded, layout)
    expand_c = _cfunc("expand", expand_fn, n_dim, n_expanded, layout)
    dims, coords = _prepare_dims_and_coords(model, shape_info, reparameterized)
    return CachedPyMCModel(
        _n_dim=n_dim,
        dims=dims,
        _coords=coords,
        _shapes={name: tuple(shape) for name, _, shape in zip(*shape_info, strict=True)},
        compiled_logp_func=logp_c,
        compiled_expand_func=expand_c,
        initial_point_func=start_fn,
        shared_data=shared_data,
        shared_var_keys={var: name for name, var in variables.items()},
        user_data=layout.pack(shared_data),
        n_expanded=n_expanded,
        shape_info=shape_info,
        logp_func=logp_fn,
        expand_func=expand_fn,
        reparameterized_names=reparameterized,
        layout=layout,
    )
