"""Model-free analyses on the bundled data: accuracy, calibration, cost; optionally against a fit.

Run: python3 -m uv run python benchmarks/kinematics.py [--result results/fit.nc]

Prints, per bundled dataset:
- the kinematic mu_s and A (divergence of xi^2) on the generating noise-free profile
  with the true stresses, against the truth;
- the Fourier shear rate's log error against the generating gammadot: first ring
  (left out by fourier_shear_rate) with the smoothed sine-series derivative and with
  one-sided differences, and the interior rings;
- F(phi) against the generating F: median ratio, bootstrap error, 2-se coverage;
- the kinematic mu_s, A with bootstrap errors on the data as measured, the time of the
  bootstrap, the same from the measured speeds with the generating stresses, and, with
  --result, the posterior mean and sd and the combined z-score.
"""

import bayes_rheo  # noqa: F401  first, before numpy: it pins OpenBLAS's kernels

# isort: split
import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))
from test_kinematics import noise_free, truth_solution, truth_stress  # noqa: E402

from bayes_rheo.analysis import kinematics as km  # noqa: E402
from bayes_rheo.io.datasets import load_datasets  # noqa: E402
from bayes_rheo.simulate import DEFAULT_SPEC  # noqa: E402


def first_ring_errors(ds):
    """log error of gammadot at the first ring (smoothed Fourier, one-sided) and interior."""
    clean = noise_free(ds)
    n = km.resolved_run(ds)
    r, v = ds.r[:n], clean.v[:n]
    h = float(np.median(np.diff(r)))
    sol = truth_solution(ds)
    true = np.interp(r, sol.r, sol.gammadot)
    out = {}
    for name, dlogv in (
        ("fourier", km.fourier_derivative(np.log(v), h, smooth=h)),
        ("one-sided", np.gradient(np.log(v), r, edge_order=2)),
    ):
        out[name] = float(np.log(0.5 * np.abs(v * dlogv - v / r) / true)[0])
    gd = km.fourier_shear_rate(clean)
    ok = np.isfinite(gd) & (ds.r <= r.max())
    err = np.abs(np.log(gd[ok] / np.interp(ds.r[ok], sol.r, sol.gammadot)))
    return out, float(np.median(err)), float(err.max())


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--result", type=Path, default=None, help="a fit of the bundled data")
    parser.add_argument("--boot", type=int, default=300)
    args = parser.parse_args()
    post = None
    if args.result:
        from bayes_rheo.io.results import load

        post = load(args.result)["posterior"].to_dataset()
    datasets = load_datasets([DEFAULT_SPEC.parent])

    print("noise-free profile, true stresses: kinematic - truth")
    for ds in datasets:
        clean = noise_free(ds)
        speed = km.fit_speed(clean, r_max=km.fit_speed(ds).r_max)
        div = km.mu_s_from_divergence(km.kinematic_length(clean, speed, truth_stress(ds)))
        print(
            f"  {ds.name:24s} mu_s {div.mu_s - ds.truth['mu_s']:+.4f}   "
            f"A {div.A / ds.truth['A'] - 1:+.2%}"
        )

    print("Fourier shear rate on noise-free profiles: log error")
    for ds in datasets:
        first, med, worst = first_ring_errors(ds)
        print(
            f"  {ds.name:24s} first ring: Fourier {first['fourier']:+.3f}, one-sided "
            f"{first['one-sided']:+.3f} | rings reported: median {med:.4f}, max {worst:.3f}"
        )

    print("Fourier shear rate and F(phi) on the data as measured")
    z_all = []
    for ds in datasets:
        gd = km.fourier_shear_rate(ds)
        ok = np.isfinite(gd)
        sol = truth_solution(ds)
        err = np.median(np.abs(np.log(gd[ok] / np.interp(ds.r[ok], sol.r, sol.gammadot))))
        F = km.fluidity_function(ds, n_boot=200)
        true = ds.truth["F_slope"] * (ds.truth["phi_rcp"] - F["phi"])
        rel = F["F_se"] / F["F"]
        z = np.log(F["F"] / true) / rel
        z_all.extend(z)
        print(
            f"  {ds.name:24s} gammadot median |log err| {err:.3f} ({ok.sum()} rings) | F/F_true "
            f"median {np.median(F['F'] / true):.2f}, se/F {np.median(rel):.2f}, "
            f"within 2 se {np.mean(np.abs(z) < 2):.0%} of {z.size}"
        )
    z_all = np.array(z_all)
    print(
        f"  all rings: within 1 se {np.mean(np.abs(z_all) < 1):.0%}, "
        f"within 2 se {np.mean(np.abs(z_all) < 2):.0%} of {z_all.size}"
    )

    print(f"kinematic mu_s, A on the data as measured ({args.boot} bootstrap resamples)")
    for ds in datasets:
        t = time.perf_counter()
        e = km.divergence_estimate(ds, n=args.boot)
        elapsed = time.perf_counter() - t
        # the same measured speeds with the generating stresses: what the stresses cost
        true_st = km.mu_s_from_divergence(km.kinematic_length(ds, stress=truth_stress(ds)))
        line = (
            f"  {ds.name:24s} mu_s {e['mu_s']:.3f} +- {e['mu_s_sd']:.3f}  "
            f"A {e['A']:.3f} +- {e['A_sd']:.3f}  (truth {ds.truth['mu_s']}, {ds.truth['A']}; "
            f"{elapsed:.1f} s; true stresses: mu_s {true_st.mu_s:.3f} A {true_st.A:.3f})"
        )
        if post is not None:
            m, a = (post[k].sel(particle=ds.particle) for k in ("mu_s", "A"))
            zm = (e["mu_s"] - float(m.mean())) / np.hypot(e["mu_s_sd"], float(m.std()))
            za = (e["A"] - float(a.mean())) / np.hypot(e["A_sd"], float(a.std()))
            line += (
                f" | posterior mu_s {float(m.mean()):.3f} +- {float(m.std()):.3f} "
                f"A {float(a.mean()):.3f} +- {float(a.std()):.3f}  z {zm:+.2f} {za:+.2f}"
            )
            P = post["P"].sel(dataset=ds.name)
            line += (
                f" | P measured {ds.P:.0f} +- {ds.P_se:.0f}, posterior "
                f"{float(P.mean()):.0f} +- {float(P.std()):.0f}, truth {ds.truth['P']:.0f}"
            )
        print(line)


if __name__ == "__main__":
    main()
