"""bayes_rheo: Bayesian inference of the nonlocal rheology of dense granular flows.

``import bayes_rheo as br``: :func:`br.load_datasets`, :func:`br.load_spec`,
:func:`br.fit` (returns a :class:`br.FitResult`), :func:`br.load`, :func:`br.validate`,
:func:`br.dataset_from_tracks` and the shipped folders ``br.BUNDLED_DATA`` and
``br.MODELS`` (:mod:`bayes_rheo.api`). They are imported on first use, so that
``import bayes_rheo`` and the command line's quick subcommands do not load PyMC.
"""

import os
import platform
import sys
import warnings
from typing import TYPE_CHECKING

from bayes_rheo._version import __version__

if TYPE_CHECKING:
    from bayes_rheo.api import (
        BUNDLED_DATA,
        MODELS,
        FitResult,
        dataset_from_tracks,
        fit,
        load,
        load_datasets,
        load_spec,
        validate,
    )


def _pin_blas_kernels() -> None:
    """Use OpenBLAS's AVX2 (Haswell) kernels on every x86-64 machine that has them.

    This is the one thing ``import bayes_rheo`` does besides defining names, and it has
    to happen at import: OpenBLAS reads ``OPENBLAS_CORETYPE`` once, when numpy loads it,
    so it must be set before the first import of numpy, and bayes_rheo's own import is
    the last point where a notebook's or a script's process can still do that.

    OpenBLAS picks its kernels by the CPU it finds (AVX-512 machines get others), and
    their rounding differs in the last bits: the posterior mode, its Hessian and so the
    chains' Laplace starts of a seeded fit then differ between machines, and the chains
    with them. Pinning one kernel set makes a seeded fit the same on every such machine.
    It acts only where numpy is imported after bayes_rheo (the command line, the batch
    workers) and ``OPENBLAS_CORETYPE`` is not set already.
    """
    if "OPENBLAS_CORETYPE" in os.environ or platform.machine().lower() not in ("x86_64", "amd64"):
        return
    try:
        with open("/proc/cpuinfo") as f:
            flags = next((line for line in f if line.startswith("flags")), "").split()
    except OSError:
        return
    if "avx2" not in flags or "fma" not in flags:
        return
    os.environ["OPENBLAS_CORETYPE"] = "Haswell"
    if "numpy" in sys.modules and "avx512f" in flags:
        # OpenBLAS chose its kernels when numpy loaded: on this CPU, not the pinned ones
        warnings.warn(
            "numpy was imported before bayes_rheo, so OpenBLAS keeps the AVX-512 kernels it "
            "chose for this CPU: a seeded fit in this process can give other draws than "
            "`bayes-rheo fit` or another machine. Import bayes_rheo first, or start Python "
            "with OPENBLAS_CORETYPE=Haswell.",
            RuntimeWarning,
            stacklevel=3,
        )


_pin_blas_kernels()


__all__ = [
    "BUNDLED_DATA", "MODELS", "FitResult", "__version__", "dataset_from_tracks", "fit", "load",
    "load_datasets", "load_spec", "validate",
]  # fmt: skip


def __getattr__(name: str):
    """Import the Python API's names from :mod:`bayes_rheo.api` on first use."""
    if name in __all__:
        from bayes_rheo import api

        return getattr(api, name)
    raise AttributeError(f"module 'bayes_rheo' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
