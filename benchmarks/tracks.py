"""How long does a million positions take to become a profile? (issue target: < 20 s).

Run: python3 -m uv run python benchmarks/tracks.py [--frames 2000] [--grains 500]
     [--repeats 3] [--link-frames 200]

Simulates ``--frames`` frames of ``--grains`` tracked grains in a small annular cell
(bayes_rheo.tracks.simulate_tracks, a flowing wall layer and a creeping bulk), then
times, as medians of ``--repeats`` runs: reading the CSV, the profile
(bayes_rheo.tracks.make_profiles, identities given) and the whole
``bayes-rheo profiles`` command. Linking (trackpy.link, positions without identities)
is timed apart, on the first ``--link-frames`` frames, and scaled per million positions.

With ``--figure PATH`` it runs the round trip instead: 3000 frames at 100 frames per
second of every grain of the cell (about 4 million positions) for ``--seeds`` seeds,
prints the coverage of the 90% and 68% intervals of v over the rings against the v(r)
the tracks were made from, the positional noise against its truth and the median
errors of phi and delta_v, and draws the first seed's profile beside v(r);
``--corr-frames``, ``--shared``, ``--layered`` and ``--noise-px`` set the fluctuations'
correlation time, the fraction of their variance a layer of grains shares, a layered
packing and the positional noise. ``--table`` prints the 68% and 90% coverage of v, the
90% coverage of delta_v where reported and the floor against what the noise implies,
for random and layered packings over correlation times and noise (1500 frames, or
100 correlation times, ``--seeds`` seeds each). ``--fit DIR`` profiles one record (10-frame correlation, half
shared) with ``bayes-rheo profiles`` and fits it with ``bayes-rheo fit``, then says
whether mu_s, A and b lie inside their 94% HDIs.
"""

import bayes_rheo  # noqa: F401  first, before numpy: it pins OpenBLAS's kernels

# isort: split
import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from bayes_rheo.cli import main as cli
from bayes_rheo.forward import physics as ph
from bayes_rheo.io.toml_text import to_toml
from bayes_rheo.tracks import (
    check_tracks,
    link,
    load_cell,
    load_tracks,
    make_profiles,
    simulate_tracks,
)

R_I, R_O, D, RHO, U, PIXEL = 0.05, 0.10, 0.004, 2500.0, 0.3, 5e-5
FLOW = dict(P=2000.0, S0=546.0, tau0=60.0, r0=0.012, mu_s=0.21, A=0.5, b=0.9, g_i=57.3, g_o=0.0057)


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--frames", type=int, default=2000)
    parser.add_argument("--grains", type=int, default=500)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--link-frames", type=int, default=200)
    parser.add_argument("--figure", type=Path, default=None)
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument(
        "--corr-frames",
        type=float,
        default=3.0,
        help="round trip: correlation time of the fluctuations [frames]",
    )
    parser.add_argument(
        "--shared",
        type=float,
        default=0.0,
        help="round trip: fraction of the fluctuation variance a layer shares",
    )
    parser.add_argument("--layered", action="store_true", help="round trip: grains in layers")
    parser.add_argument("--noise-px", type=float, default=0.1, help="round trip: noise [px]")
    parser.add_argument(
        "--table", action="store_true",
        help="coverage by correlation time, sharing, packing and noise (1500 frames)",
    )  # fmt: skip
    parser.add_argument(
        "--fit", type=Path, default=None,
        help="profile one tracked record into DIR and fit it (mu_s, A, b against the truth)",
    )  # fmt: skip
    args = parser.parse_args()
    grid = np.linspace(R_I, R_O, 1500)
    log_v = np.log(
        np.maximum(ph.speed_profile(grid, R_i=R_I, R_o=R_O, d=D, rho=RHO, **FLOW), 1e-12)
    )

    def speed(r):
        return np.exp(np.interp(r, grid, log_v))

    if args.figure is not None:
        return roundtrip(
            speed, grid, args.figure, args.seeds, args.corr_frames, args.shared, args.layered,
            args.noise_px,
        )  # fmt: skip
    if args.table:
        return table(speed, grid, args.seeds)
    if args.fit is not None:
        return fit_tracked(speed, args.fit)
    t = time.perf_counter()
    sim = simulate_tracks(
        speed, R_i=R_I, R_o=R_O, d=D, dv=lambda r: 0.3 * speed(r) + 1e-6, frames=args.frames,
        frame_rate=1000.0, pixel_size=PIXEL, noise_px=0.1, missing=0.02,
        max_grains=args.grains, seed=0,
    )  # fmt: skip
    n = len(sim.tracks)
    print(
        f"simulated {n} positions ({args.frames} frames x {args.grains} grains, 2% missed) "
        f"in {time.perf_counter() - t:.1f} s"
    )
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        tracks = tmp / "tracks.csv"
        sim.tracks.to_csv(tracks, index=False)
        cell_path = tmp / "cell.toml"
        cell = cell_for(sim, tmp, 1000.0, f"[{sim.centre[0]}, {sim.centre[1]}]")
        read, prof, whole = [], [], []
        for k in range(args.repeats):
            t = time.perf_counter()
            df = load_tracks(tracks)
            read.append(time.perf_counter() - t)
            t = time.perf_counter()
            make_profiles(df, cell, linked=False)
            prof.append(time.perf_counter() - t)
            t = time.perf_counter()
            assert cli(["profiles", str(tracks), "--cell", str(cell_path), "--out",
                        str(tmp / f"run{k}" / "bench")]) == 0  # fmt: skip
            whole.append(time.perf_counter() - t)
        part = sim.tracks[sim.tracks["frame"] < args.link_frames].drop(columns="particle")
        t = time.perf_counter()
        link(check_tracks(part), cell)
        t_link = time.perf_counter() - t
    print(
        f"read CSV: median {np.median(read):.1f} s; profile: median {np.median(prof):.1f} s; "
        f"bayes-rheo profiles (read + profile + write): median {np.median(whole):.1f} s "
        f"of {args.repeats}; per million positions {np.median(whole) / n * 1e6:.1f} s "
        "(target < 20 s)"
    )
    print(
        f"trackpy.link of {len(part)} positions: {t_link:.1f} s, "
        f"{t_link / len(part) * 1e6:.0f} s per million positions"
    )


def cell_for(sim, tmp, frame_rate, centre, noise=None):
    meta = {
        "dataset": "bench", "particle": "glass-circle", "material": "glass", "d": D,
        "rho": RHO, "shape": {"circle": 1.0},
        "cell": {"R_i": R_I, "R_o": R_O, "wall_speed": U},
        "stress": {"P": 2000.0, "P_se": 40.0},
    }  # fmt: skip
    path = tmp / "cell.toml"
    path.write_text(
        to_toml(meta) + f"\n[tracks]\npixel_size = {PIXEL}\nframe_rate = {frame_rate}\n"
        f"centre = {centre}\ngrain_area = {sim.grain_area}\n"
        + (f"positional_noise = {noise}\n" if noise is not None else "")
    )
    return load_cell(path)


def roundtrip(speed, grid, figure, seeds, corr_frames=3.0, shared=0.0, layered=False,
              noise_px=0.1, frames=3000, quiet=False, given=False, rattle=None):  # fmt: skip
    """Profiles of ``seeds`` simulated records against the v(r) they were made from."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    def dv(r):
        return 0.3 * speed(r) + 1e-6

    z_all, zdv_all, floors = [], [], []
    for seed in range(11, 11 + seeds):
        sim = simulate_tracks(
            speed, R_i=R_I, R_o=R_O, d=D, dv=dv, phi=0.8, frames=frames, frame_rate=100.0,
            pixel_size=PIXEL, noise_px=noise_px, missing=0.02, seed=seed,
            corr_frames=corr_frames, shared=shared, layered=layered, rattle=rattle,
        )  # fmt: skip
        with tempfile.TemporaryDirectory() as tmp:
            cell = cell_for(sim, Path(tmp), 100.0, '"fit"', sim.sigma if given else None)
            prof = make_profiles(check_tracks(sim.tracks), cell, linked=False)
        t = prof.table
        z = (t["v"] - speed(t["r"])) / t["v_se"]
        z_all.append(z.to_numpy())
        zdv = ((t["dv"] - dv(t["r"])) / t["dv_se"]).dropna()
        zdv_all.append(zdv.to_numpy())
        edges = prof.edges
        ring = np.searchsorted(edges, t["r"], side="right") - 1
        # the floor N grains at rest over the record would show: sqrt(2 / N) sigma f / T
        grains = np.histogram(sim.radii[0], edges)[0][ring]
        implied = np.median(np.sqrt(2 / grains[grains > 0]) * sim.sigma * 100.0 / frames)
        floors.append(prof.tracking["floor"] / implied)
        phi_err = np.nanmedian(np.abs(t["phi"] / sim.packing(edges)[ring] - 1))
        rel = np.abs(t["dv"] / dv(t["r"]) - 1).dropna()
        dv_err = np.median(rel) if rel.size else np.nan
        if not quiet:
            print(
                f"seed {seed}: {len(sim.tracks)} positions, {len(t)} rings, 90% coverage "
                f"{np.mean(np.abs(z) < 1.645):.3f}, 68% {np.mean(np.abs(z) < 1):.3f}; "
                f"positional noise {prof.tracking['positional_noise']:.3g} m (truth "
                f"{sim.sigma:.3g}); floor {prof.tracking['floor']:.2g} m/s "
                f"({floors[-1]:.2f} x what the noise implies); median |phi error| "
                f"{phi_err:.2%}, |dv error| {dv_err:.2%} in {zdv.size} rings with delta_v; "
                f"block {prof.tracking['block_frames']} frames"
            )
        if seed == 11 and figure is not None:
            fig, ax = plt.subplots(1, 2, figsize=(10, 3.8))
            x = (t["r"] - R_I) / D
            ax[0].errorbar(
                x,
                t["v"],
                yerr=t["v_se"],
                fmt="o",
                ms=3,
                label=f"bayes-rheo profiles ({len(sim.tracks) / 1e6:.1f}M positions)",
            )
            ax[0].plot(
                (grid - R_I) / D, speed(grid), "k-", lw=1, label="v(r) the tracks were made from"
            )
            ax[0].axhline(prof.tracking["floor"], color="grey", ls=":", label="tracking floor")
            ax[0].set(yscale="log", xlabel="(r - R_i) / d", ylabel="v [m/s]")
            ax[0].legend(fontsize=7)
            ax[1].axhline(0, color="k", lw=0.5)
            ax[1].axhspan(-1.645, 1.645, color="C0", alpha=0.15, label="90% interval")
            ax[1].plot(x, z, "o", ms=3)
            ax[1].set(xlabel="(r - R_i) / d", ylabel="(v - v_true) / v_se")
            ax[1].legend(fontsize=7)
            fig.tight_layout()
            fig.savefig(figure, dpi=110)
    z, zdv = np.concatenate(z_all), np.concatenate(zdv_all)
    out = {
        "rings": z.size,
        "cov90": np.mean(np.abs(z) < 1.645),
        "cov68": np.mean(np.abs(z) < 1),
        "dv_rings": zdv.size,
        "dv_cov90": np.mean(np.abs(zdv) < 1.645) if zdv.size else np.nan,
        "floor": float(np.median(floors)),
    }
    if not quiet:
        print(
            f"all seeds: {z.size} rings, 90% coverage {out['cov90']:.3f}, 68% coverage "
            f"{out['cov68']:.3f}; delta_v 90% coverage {out['dv_cov90']:.3f} in "
            f"{zdv.size} rings; floor {out['floor']:.2f} x implied; figure {figure}"
        )
    return out


def fit_tracked(speed, out: Path):
    """Profile one tracked record and fit it: are mu_s, A and b inside their 94% HDIs?"""
    import arviz as az

    from bayes_rheo.io.results import load

    def dv(r):
        return 0.3 * speed(r) + 1e-6

    sim = simulate_tracks(
        speed, R_i=R_I, R_o=R_O, d=D, dv=dv, phi=0.8, frames=3000, frame_rate=100.0,
        pixel_size=PIXEL, noise_px=0.1, missing=0.02, seed=11, corr_frames=10, shared=0.5,
    )  # fmt: skip
    out.mkdir(parents=True, exist_ok=True)
    tracks = out / "tracks.parquet"
    sim.tracks.to_parquet(tracks)
    rng = np.random.default_rng(11)
    meta = {
        "dataset": "tracked", "particle": "glass-circle", "material": "glass", "d": D,
        "rho": RHO, "shape": {"circle": 1.0},
        "cell": {"R_i": R_I, "R_o": R_O, "wall_speed": U},
        "stress": {"P": FLOW["P"] * (1 + 0.02 * rng.standard_normal()), "P_se": 0.02 * FLOW["P"],
                   "tau_i": FLOW["S0"] * (1 + 0.05 * rng.standard_normal()),
                   "tau_i_se": 0.05 * FLOW["S0"]},
        "slow_run": {"mu_s": FLOW["mu_s"] + 0.01 * rng.standard_normal(), "mu_s_se": 0.01},
    }  # fmt: skip
    cell = out / "cell.toml"
    cell.write_text(
        to_toml(meta) + f'\n[tracks]\npixel_size = {PIXEL}\nframe_rate = 100.0\ncentre = "fit"\n'
        f"grain_area = {sim.grain_area}\n"
    )
    dataset = out / "tracked"
    if not dataset.exists():
        assert cli(["profiles", str(tracks), "--cell", str(cell), "--out", str(dataset)]) == 0
    result = out / "fit.nc"
    if not result.exists():
        assert cli(["fit", str(dataset), "--out", str(result), "--seed", "2"]) == 0
    post = load(result)["posterior"]
    for name in ("mu_s", "A", "b"):
        x = post[name].isel(particle=0)
        lo, hi = np.asarray(az.hdi(x, prob=0.94))
        truth = FLOW[name]
        print(
            f"{name}: truth {truth:.3g}, posterior mean {float(x.mean()):.3g}, 94% HDI "
            f"[{lo:.3g}, {hi:.3g}]: {'inside' if lo <= truth <= hi else 'OUTSIDE'}"
        )


def table(speed, grid, seeds):
    """Coverage by correlation time, layer sharing and packing, noise 0.1 and 0.3 px.

    Layered packings rattle as their fluctuations carry them (the simulator's default);
    the last rows rattle to a twentieth of a grain at the frame scale everywhere, where
    the positional noise cannot be read from the grains' own displacements.
    """
    print(
        "| packing | correlation [frames] | shared | noise [px] | frames | rings | 90% | 68% | "
        "delta_v 90% (rings) | floor / implied |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|")
    configs = ((3, 0.0, 0.1), (10, 0.5, 0.1), (30, 0.5, 0.1), (5, 0.5, 0.3))
    rows = [("random", False, False, None, configs)]
    rows += [("layered", True, False, None, configs)]
    rows += [("layered, noise given", True, True, None, configs)]
    rows += [("layered, cage rattle 0.05 d", True, False, 0.05, configs[:1])]
    rows += [("layered, cage rattle 0.05 d, noise given", True, True, 0.05, configs[:1])]
    for packing, layered, given, rattle, cases in rows:
        for corr, shared, noise in cases:
            # a record of at least 100 correlation times, so that rings hold their blocks
            frames = max(1500, 100 * corr)
            o = roundtrip(speed, grid, None, seeds, corr, shared, layered, noise, frames=frames,
                          quiet=True, given=given, rattle=rattle)  # fmt: skip
            print(
                f"| {packing} | {corr} | {shared} | {noise} | "
                f"{frames} | {o['rings']} | {o['cov90']:.3f} | {o['cov68']:.3f} | "
                f"{o['dv_cov90']:.3f} ({o['dv_rings']}) | {o['floor']:.2f} |",
                flush=True,
            )


if __name__ == "__main__":
    main()
