"""The wheel works outside the checkout: specs and bundled data are package data.

Slow (opt-in: -m slow): builds the wheel, installs it into a fresh virtual environment
in a temporary folder (uv, from its cache), and runs the CLI and the tour notebook (fast
mode, on the Python API) there with the working directory outside the repository.
"""

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


def _uv() -> list[str]:
    """A working uv command (run from the checkout, where pyenv's shim resolves)."""
    candidates = [[shutil.which("uv")], [sys.executable, "-m", "uv"], ["python3", "-m", "uv"]]
    for cmd in candidates:
        if cmd[0] is None:
            continue
        probe = subprocess.run([*cmd, "--version"], cwd=ROOT, capture_output=True)
        if probe.returncode == 0:
            return cmd
    pytest.skip("uv is not installed")


def _run(cmd, cwd, env=None):
    done = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True)
    assert done.returncode == 0, f"{cmd}\n{done.stdout}\n{done.stderr}"
    return done


@pytest.mark.slow
def test_the_wheel_runs_validate_simulate_and_fit_outside_the_checkout(tmp_path):
    uv = _uv()
    _run([*uv, "build", "--wheel", "--out-dir", str(tmp_path / "dist"), str(ROOT)], cwd=ROOT)
    (wheel,) = (tmp_path / "dist").glob("bayes_rheo-*.whl")
    venv = tmp_path / "venv"
    _run([*uv, "venv", "--python", "3.12", str(venv)], cwd=ROOT)
    python = venv / "bin" / "python"
    _run([*uv, "pip", "install", "--python", str(python), str(wheel)], cwd=ROOT)
    env = {k: v for k, v in os.environ.items() if k not in ("VIRTUAL_ENV", "PYTHONPATH")}
    env["PATH"] = f"{venv / 'bin'}{os.pathsep}{env['PATH']}"
    work = tmp_path / "elsewhere"
    work.mkdir()
    # the package resolves its shipped folders inside site-packages, not in the repo
    where = _run(
        [
            str(python),
            "-c",
            "from bayes_rheo.io.resources import BUNDLED_DATA; print(BUNDLED_DATA)",
        ],
        cwd=work,
        env=env,
    ).stdout.strip()
    assert "site-packages" in where and not where.startswith(str(ROOT))
    cli = str(venv / "bin" / "bayes-rheo")
    assert _run([cli, "validate"], cwd=work, env=env).stdout.count("ok  ") == 8
    _run([cli, "simulate", "--check"], cwd=work, env=env)
    fit = _run(
        [cli, "fit", f"{where}/acrylic-circle-10kPa", "--model", "unpooled", "--chains", "1",
         "--draws", "20", "--tune", "20", "--out", "out/fit.nc", "--no-progress"],
        cwd=work,
        env=env,
    )  # fmt: skip
    assert (work / "out" / "fit.nc").exists(), fit.stderr
    _run([cli, "summary", "out/fit.nc", "--format", "json"], cwd=work, env=env)
    # the tour notebook, copied out of the checkout, on the installed package alone
    _run([*uv, "pip", "install", "--python", str(python), "nbclient", "nbformat", "ipykernel"],
         cwd=ROOT)  # fmt: skip
    shutil.copy(ROOT / "notebooks" / "tour.ipynb", work / "tour.ipynb")
    code = (
        "import nbformat\n"
        "from nbclient import NotebookClient\n"
        "nb = nbformat.read('tour.ipynb', as_version=4)\n"
        "NotebookClient(nb, timeout=1800, kernel_name='python3').execute()\n"
        "text = ''.join(o.get('text', '') for c in nb.cells if c.cell_type == 'code'"
        " for o in c.outputs)\n"
        "assert 'mode: fast' in text and 'verdict' in text, text[-2000:]\n"
        "import bayes_rheo\n"
        "print(bayes_rheo.__file__)\n"
    )
    tour = _run([str(python), "-c", code], cwd=work, env={**env, "BAYES_RHEO_FAST": "1"})
    assert "site-packages" in tour.stdout, tour.stdout
