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
``--corr-frames`` and ``--shared`` set the fluctuations' correlation time and the
fraction of their variance a layer of grains shares.
"""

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
    ring_edges,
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
    args = parser.parse_args()
    grid = np.linspace(R_I, R_O, 1500)
    log_v = np.log(
        np.maximum(ph.speed_profile(grid, R_i=R_I, R_o=R_O, d=D, rho=RHO, **FLOW), 1e-12)
    )

    def speed(r):
        return np.exp(np.interp(r, grid, log_v))

    if args.figure is not None:
        return roundtrip(speed, grid, args.figure, args.seeds, args.corr_frames, args.shared)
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


def cell_for(sim, tmp, frame_rate, centre):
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
    )
    return load_cell(path)


def roundtrip(speed, grid, figure, seeds, corr_frames=3.0, shared=0.0):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    def dv(r):
        return 0.3 * speed(r) + 1e-6

    z_all = []
    for seed in range(11, 11 + seeds):
        sim = simulate_tracks(
            speed, R_i=R_I, R_o=R_O, d=D, dv=dv, phi=0.8, frames=3000, frame_rate=100.0,
            pixel_size=PIXEL, noise_px=0.1, missing=0.02, seed=seed, corr_frames=corr_frames,
            shared=shared,
        )  # fmt: skip
        with tempfile.TemporaryDirectory() as tmp:
            cell = cell_for(sim, Path(tmp), 100.0, '"fit"')
            prof = make_profiles(check_tracks(sim.tracks), cell, linked=False)
        t = prof.table
        z = (t["v"] - speed(t["r"])) / t["v_se"]
        z_all.append(z.to_numpy())
        w, start = prof.tracking["ring_width"], prof.tracking["ring_start"]
        edges = ring_edges(R_I, R_O, D, w / D)
        ring = np.floor((t["r"] - start) / w).astype(int)
        phi_err = np.nanmedian(np.abs(t["phi"] / sim.packing(edges)[ring] - 1))
        dv_err = np.nanmedian(np.abs(t["dv"] / dv(t["r"]) - 1))
        print(
            f"seed {seed}: {len(sim.tracks)} positions, {len(t)} rings, 90% coverage "
            f"{np.mean(np.abs(z) < 1.645):.3f}, 68% {np.mean(np.abs(z) < 1):.3f}; positional "
            f"noise {prof.tracking['positional_noise']:.3g} m (truth {sim.sigma:.3g}); "
            f"floor {prof.tracking['floor']:.2g} m/s; median |phi error| {phi_err:.2%}, "
            f"|dv error| {dv_err:.2%}; block {prof.tracking['block_frames']} frames"
        )
        if seed == 11:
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
    z = np.concatenate(z_all)
    print(
        f"all seeds: {z.size} rings, 90% coverage {np.mean(np.abs(z) < 1.645):.3f}, "
        f"68% coverage {np.mean(np.abs(z) < 1):.3f}; figure {figure}"
    )


if __name__ == "__main__":
    main()
