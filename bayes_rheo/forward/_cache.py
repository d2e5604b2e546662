"""numba's disk cache of the fused kernel, kept outside the source tree and keyed by content.

numba caches a ``cache=True`` function next to its source (``__pycache__``) by default,
so every fresh clone or new install compiled the kernel again (15 s on 2 cores), even on
a machine that had compiled the same source before. This matters where nothing else
compiles: PyTensor's cache of the log density lives outside the tree and is found, but
the post-processing calls the kernel directly.

:class:`KernelCacheLocator` sends the functions of :mod:`bayes_rheo.forward.kernel` to one
directory per user, independent of where the source lives:
``$NUMBA_CACHE_DIR/bayes_rheo-kernel`` if that variable is set (as the tests set it to
isolate their caches), else ``bayes_rheo/numba`` under the user cache directory.
numba's own checks decide whether an entry is valid:
- the content hash of the kernel's source and of ``params.py``, whose names it freezes
  in (the stamp);
- the function's bytecode;
- numba's version;
- the CPU (target and features).
So an edited kernel or another machine compiles afresh, and the machine code it loads is
what a fresh compile would give. The locator is registered at import, ahead of numba's
own, and takes only this package's kernel module.
"""

from __future__ import annotations

import hashlib
import os

import numba
from numba.core.caching import CacheImpl, _CacheLocator, _SourceFileBackedLocatorMixin
from numba.misc.appdirs import AppDirs

_HERE = os.path.dirname(os.path.realpath(__file__))
#: The module whose functions this locator caches.
KERNEL_FILE = os.path.join(_HERE, "kernel.py")
#: The parameters' names, which the kernel freezes in as constants (numba's index holds
#: the bytecode, not the values of the globals it reads): part of the stamp.
PARAMS_FILE = os.path.join(_HERE, "params.py")


def cache_root() -> str:
    """Return the directory of the kernel's compiled code (under ``NUMBA_CACHE_DIR`` if set)."""
    if numba.config.CACHE_DIR:
        return os.path.join(numba.config.CACHE_DIR, "bayes_rheo-kernel")
    return os.path.join(AppDirs(appname="bayes_rheo", appauthor=False).user_cache_dir, "numba")


class KernelCacheLocator(_SourceFileBackedLocatorMixin, _CacheLocator):
    """Locate the cache of :mod:`bayes_rheo.forward.kernel`'s functions in :func:`cache_root`."""

    def __init__(self, py_func, py_file):
        self._py_file = py_file
        self._lineno = py_func.__code__.co_firstlineno
        self._cache_path = cache_root()

    def get_cache_path(self) -> str:
        return self._cache_path

    def get_source_stamp(self) -> str:
        """Return the content hash of the kernel and of the parameters' names it reads."""
        digest = hashlib.sha256()
        for path in (self._py_file, PARAMS_FILE):
            with open(path, "rb") as f:
                digest.update(f.read())
        return digest.hexdigest()

    @classmethod
    def from_function(cls, py_func, py_file):
        if os.path.realpath(py_file) != KERNEL_FILE:
            return None
        # None (numba then tries its own locators) if the directory cannot be written
        return super().from_function(py_func, py_file)


if KernelCacheLocator not in CacheImpl._locator_classes:
    CacheImpl._locator_classes.insert(0, KernelCacheLocator)
