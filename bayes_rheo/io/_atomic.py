"""Atomic file output: write beside the target, then rename over it."""

from __future__ import annotations

import os
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path


@contextmanager
def atomic_path(path: Path | str, suffix: str = "") -> Iterator[Path]:
    """Yield a temporary file name beside ``path``; on success it is renamed to ``path``.

    An interrupted or failed write leaves ``path`` as it was and removes the temporary
    file, so no reader ever sees a half-written file. ``suffix`` keeps an extension
    for writers that choose the format by it (matplotlib, NetCDF).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=suffix)
    os.close(fd)
    try:
        yield Path(tmp)
        # mkstemp creates the file 0600; a result gets the permissions any new file would
        os.chmod(tmp, file_mode())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def file_mode() -> int:
    """Return the mode a new file gets under the process umask (``0o666 & ~umask``)."""
    mask = os.umask(0o022)  # read by setting it, then restoring it
    os.umask(mask)
    return 0o666 & ~mask
