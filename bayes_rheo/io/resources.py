"""The files bayes_rheo ships: the model specs (``models/``) and the bundled datasets (``data/``).

Their one copy is the checkout's top-level ``models/`` and ``data/`` (the project's
layout); a wheel carries them inside the package as ``bayes_rheo/models`` and
``bayes_rheo/data`` (``[tool.hatch.build.targets.wheel.force-include]``), found through
:mod:`importlib.resources`. An editable install or a checkout has no copy inside the
package, so the top-level folder beside it is used.
"""

from __future__ import annotations

from importlib.resources import files
from pathlib import Path


def shipped(name: str) -> Path:
    """Folder of shipped files ``name`` (``"models"`` or ``"data"``).

    Raises
    ------
    FileNotFoundError
        Neither in the installed package nor beside it (a broken installation).
    """
    packaged = Path(str(files("bayes_rheo") / name))
    if packaged.is_dir():
        return packaged
    checkout = Path(__file__).resolve().parents[2] / name
    if checkout.is_dir():
        return checkout
    raise FileNotFoundError(
        f"bayes_rheo's {name}/ folder is neither in the installed package ({packaged}) "
        f"nor beside it ({checkout}): reinstall bayes_rheo"
    )


#: The bundled synthetic datasets (``data/``): what ``bayes-rheo fit`` fits by default.
BUNDLED_DATA = shipped("data")
