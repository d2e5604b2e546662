"""The rival rheologies' forward models: accuracy at the fit's resolution, and kernel cost.

For the cooperative model with the exponent of the cooperative length free (``xi = A d
|mu - mu_s|^-nu``, ``models/free_exponent.toml``):

- accuracy: max |d log v| over the rings (v above 1e-6 of its largest) at 8 and 16 cells
  per grain against 256, and against scipy's solve_bvp, for nu = 0.35, 0.5, 0.8 in
  three flows (flowing at the wall, a zero-flux wall, creeping);
- cost: the fused kernel's log v and Jacobian for each bundled dataset alone (its own
  layout and the truth it was simulated from), the exponent fixed against free, in
  interleaved repeats of the same run: medians and their ratio.

Run: python3 -m uv run python benchmarks/rheologies.py
"""

import bayes_rheo  # noqa: F401  first, before numpy: it pins OpenBLAS's kernels

# isort: split
import random
import sys
import time
import tomllib
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))
from test_physics import ACRYLIC, R_I, R_O, independent_bvp, rings  # noqa: E402

from bayes_rheo.forward import kernel  # noqa: E402
from bayes_rheo.forward import physics as ph  # noqa: E402
from bayes_rheo.forward.grid import Grid  # noqa: E402
from bayes_rheo.io.datasets import load_datasets  # noqa: E402
from bayes_rheo.io.resources import BUNDLED_DATA  # noqa: E402
from bayes_rheo.io.spec import load_spec  # noqa: E402
from bayes_rheo.problem import resolve  # noqa: E402

FLOWS = {
    "flowing at the wall": (1.02, 0.28, 1.1, 1e-4, "dirichlet"),
    "zero-flux wall": (1.04, 0.3, 1.0, 0.0, "zero_flux"),
    "creeping": (0.97, 0.2, 1.0, 0.0, "dirichlet"),
}


def accuracy() -> None:
    print("max |d log v| (v >= 1e-6 max): 8 and 16 cells per grain vs 256; vs solve_bvp")
    print(f"{'nu':>5} {'flow':<20} {'8/grain':>9} {'16/grain':>9} {'solve_bvp':>10}")
    for nu in (0.35, 0.5, 0.8):
        for label, (ratio, A, b, g_o, inner) in FLOWS.items():
            params = dict(ACRYLIC, S0=ratio * 0.24e4, mu_s=0.24, A=A, b=b, g_i=1.0, g_o=g_o, nu=nu)
            r = rings(R_I, R_O, params["d"])
            v = {
                c: ph.speed_profile(
                    r, inner=inner, grid=Grid.default(R_I, R_O, params["d"], c), **params
                )
                for c in (8, 16, 256)
            }
            keep = v[256] >= 1e-6 * v[256].max()

            def err(a, ref, keep=keep):
                return np.max(np.abs(np.log(a[keep] / ref[keep])))

            with np.errstate(all="ignore"):
                try:
                    bvp = f"{err(v[16], independent_bvp(params, r, inner)):.1e}"
                except AssertionError:
                    bvp = "no conv."
            print(
                f"{nu:>5} {label:<20} {err(v[8], v[256]):>9.1e} {err(v[16], v[256]):>9.1e} "
                f"{bvp:>10}"
            )


def cost(repeats: int = 30, number: int = 200) -> None:
    datasets = load_datasets(BUNDLED_DATA)
    problem = resolve(datasets, load_spec("cooperative"))
    layout, offsets, r_eval = problem.kernel_inputs()
    calls = {}
    for k, ds in enumerate(datasets):
        truth = tomllib.loads((ds.path / "meta.toml").read_text())["provenance"]["truth"]
        p = np.array([[truth.get(name, 0.5) for name in kernel.PARAMS]])
        p[0, kernel.PARAMS.index("nu")] = 0.42
        rings_k = np.ascontiguousarray(r_eval[offsets[k] : offsets[k + 1]])
        off = np.array([0, rings_k.size])
        fixed = layout[k : k + 1].copy()
        free = fixed.copy()
        free[0, 7] = kernel.FREE_EXPONENT
        for kind, lay in (("fixed", fixed), ("free", free)):
            calls[(ds.name, kind)] = (p, lay, off, rings_k)
    for args in calls.values():
        kernel.log_speed_batch(*args)
    times = {key: [] for key in calls}
    keys = list(calls)
    for _ in range(repeats):
        random.shuffle(keys)
        for key in keys:
            args = calls[key]
            t = time.perf_counter()
            for _ in range(number):
                kernel.log_speed_batch(*args)
            times[key].append((time.perf_counter() - t) / number * 1e6)
    print(
        f"\nkernel log v + Jacobian per dataset, medians of {repeats} interleaved repeats "
        f"of {number} calls [us]; free exponent at nu = 0.42"
    )
    print(f"{'dataset':<26} {'n':>4} {'rings':>5} {'fixed':>8} {'free':>8} {'ratio':>6}")
    ratios = []
    for k, ds in enumerate(datasets):
        a = np.median(times[(ds.name, "fixed")])
        b = np.median(times[(ds.name, "free")])
        ratios.append(b / a)
        n_rings = offsets[k + 1] - offsets[k]
        print(
            f"{ds.name:<26} {int(layout[k, 4]):>4} {n_rings:>5} {a:>8.1f} {b:>8.1f} {b / a:>6.2f}"
        )
    print(f"ratio free / fixed: median {np.median(ratios):.2f}, max {np.max(ratios):.2f}")


if __name__ == "__main__":
    accuracy()
    cost()
