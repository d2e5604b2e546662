"""bayes_rheo: Bayesian inference of the nonlocal rheology of dense granular flows."""

import os
import platform


def _pin_blas_kernels() -> None:
    """Use OpenBLAS's AVX2 (Haswell) kernels on every x86-64 machine that has them.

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
    if "avx2" in flags and "fma" in flags:
        os.environ["OPENBLAS_CORETYPE"] = "Haswell"


_pin_blas_kernels()

__version__ = "0.1.0"
