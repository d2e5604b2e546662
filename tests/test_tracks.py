"""Particle tracks to a dataset: round trips through the track simulator, and bad input."""

import re

import numpy as np
import pandas as pd
import pytest

from bayes_rheo.cli import main
from bayes_rheo.forward import physics as ph
from bayes_rheo.io.datasets import load_dataset
from bayes_rheo.io.toml_text import to_toml
from bayes_rheo.tracks import (
    TracksError,
    check_tracks,
    edges_between_layers,
    fit_centre,
    load_cell,
    load_tracks,
    make_profiles,
    ring_edges,
    ring_overlap,
    simulate_tracks,
)

# a small cell that flows at the inner wall and creeps beyond (the mixed design's cell)
R_I, R_O, D, RHO, U = 0.05, 0.10, 0.004, 2500.0, 0.3
FLOW = dict(P=2000.0, S0=546.0, tau0=60.0, r0=0.012, mu_s=0.21, A=0.5, b=0.9, g_i=57.3, g_o=0.0057)
PIXEL = 5e-5
GRID = np.linspace(R_I, R_O, 1500)
# v(R_o) = 0 at the fixed wall: the log is taken above a floor far below the tracking's
LOG_V = np.log(np.maximum(ph.speed_profile(GRID, R_i=R_I, R_o=R_O, d=D, rho=RHO, **FLOW), 1e-12))


def speed(r):
    return np.exp(np.interp(r, GRID, LOG_V))


def fluctuation(r):
    return 0.3 * speed(r) + 1e-6


def meta(name="glass-from-tracks"):
    return {
        "dataset": name,
        "particle": "glass-circle",
        "material": "glass",
        "d": D,
        "rho": RHO,
        "shape": {"circle": 1.0},
        "cell": {"R_i": R_I, "R_o": R_O, "wall_speed": U},
        "stress": {"P": 2000.0, "P_se": 40.0, "tau_i": 800.0, "tau_i_se": 40.0},
    }


def cell_file(tmp_path, sim, **tracks):
    table = {"pixel_size": PIXEL, "frame_rate": 100.0, "grain_area": sim.grain_area} | tracks
    lines = [to_toml(meta()), "[tracks]"]
    for key, value in table.items():
        if isinstance(value, tuple | list):
            value = "[" + ", ".join(repr(float(x)) for x in value) + "]"
        elif isinstance(value, str):
            value = f'"{value}"'
        lines.append(f"{key} = {value}")
    if "centre" not in table:
        lines.append(f"centre = [{sim.centre[0]!r}, {sim.centre[1]!r}]")
    path = tmp_path / "cell.toml"
    path.write_text("\n".join(lines) + "\n")
    return path


@pytest.fixture(scope="module")
def sims():
    return [
        simulate_tracks(
            speed,
            R_i=R_I,
            R_o=R_O,
            d=D,
            dv=fluctuation,
            phi=0.8,
            frames=1500,
            frame_rate=100.0,
            pixel_size=PIXEL,
            noise_px=0.1,
            missing=0.02,
            max_grains=700,
            seed=seed,
        )  # fmt: skip
        for seed in range(3)
    ]


def test_tracks_give_back_the_speed_profile_within_its_errors(sims, tmp_path):
    z = []
    for sim in sims:
        cell = load_cell(cell_file(tmp_path, sim))
        prof = make_profiles(check_tracks(sim.tracks), cell, linked=False)
        t = prof.table
        z.append((t["v"] - speed(t["r"])) / t["v_se"])
        assert prof.tracking["positional_noise"] == pytest.approx(sim.sigma, rel=0.2)
    z = np.concatenate(z)
    coverage = np.mean(np.abs(z) < 1.645)
    print(f"90% coverage over {z.size} rings: {coverage:.3f}")
    assert 0.8 <= coverage <= 0.97
    # the profile spans the decades of a flow that creeps beyond the wall layer
    assert t["v"].max() / t["v"].min() > 1e3


def test_a_layered_packing_keeps_every_layer_in_one_ring(tmp_path):
    from types import SimpleNamespace

    # grains in layers a diameter apart from the wall (centres at R_i + d/2 + k d), each
    # at its layer's speed: every layer would sit on an edge of rings from R_i
    rng = np.random.default_rng(5)
    layers = R_I + D / 2 + D * np.arange(6)
    per = (2 * np.pi * layers / D * 0.9).astype(int)
    r0 = np.repeat(layers, per)
    theta0 = np.concatenate([np.linspace(0, 2 * np.pi, n, endpoint=False) for n in per])
    frames = np.arange(300)
    theta = theta0[None, :] + speed(r0)[None, :] / r0[None, :] * frames[:, None] / 100.0
    centre = (R_O / PIXEL * 1.02,) * 2
    noise = 0.1 * rng.standard_normal((2, *theta.shape))
    df = pd.DataFrame({
        "frame": np.repeat(frames, r0.size),
        "x": (centre[0] + r0 * np.cos(theta) / PIXEL + noise[0]).ravel(),
        "y": (centre[1] + r0 * np.sin(theta) / PIXEL + noise[1]).ravel(),
        "particle": np.tile(np.arange(r0.size), frames.size),
    })  # fmt: skip
    sim = SimpleNamespace(centre=centre, grain_area=np.pi * D * D / 4)
    prof = make_profiles(check_tracks(df), load_cell(cell_file(tmp_path, sim)), linked=False)
    r = prof.table["r"].to_numpy()
    # one ring per layer, at the layer's radius
    assert r.size == layers.size, r
    np.testing.assert_allclose(r, layers, atol=D / 50)
    assert np.all(np.abs(prof.table["v"] / speed(layers) - 1) < 0.01)
    # phi: every layer's grains share their area with the rings beside theirs (counting
    # centres gave phi > 1 and dropped it silently)
    w = prof.tracking["ring_width"]
    inner = np.arcsin(0.5) + 0.5 * np.sqrt(0.75)  # a disk's share within d/4 of its centre
    expected = per * (2 * inner / np.pi) * sim.grain_area / (2 * np.pi * layers * w)
    np.testing.assert_allclose(prof.table["phi"], expected, rtol=0.02)
    assert not any(m.startswith("phi left out") for m in prof.messages)
    w, start = prof.tracking["ring_width"], prof.tracking["ring_start"]
    assert abs((layers[0] - start) / w % 1.0 - 0.5) < 1e-9
    for width in (0.5, 1.0, 1.5, 3.0):
        edges = ring_edges(R_I, R_O, D, width)
        assert edges[0] >= R_I and edges[-1] <= R_O + 1e-12
        k = np.searchsorted(edges, layers[0]) - 1
        inside = edges[k] + D / 8 <= layers[0] <= edges[k + 1] - D / 8
        assert inside or edges[0] == R_I


def test_fluctuation_and_packing_within_their_errors(sims, tmp_path):
    sim = sims[0]
    cell = load_cell(cell_file(tmp_path, sim))
    prof = make_profiles(check_tracks(sim.tracks), cell, linked=False)
    t = prof.table.dropna(subset=["dv"])
    rel = np.abs(t["dv"] / fluctuation(t["r"]) - 1)
    assert np.median(rel) < 0.05, rel.to_numpy()
    edges = prof.edges
    assert edges[0] == pytest.approx(prof.tracking["ring_start"])
    truth = sim.packing(edges)
    ring = np.searchsorted(edges, prof.table["r"], side="right") - 1
    phi = prof.table[["phi", "phi_se"]].assign(truth=truth[ring]).dropna()
    z = (phi["phi"] - phi["truth"]) / np.hypot(phi["phi_se"], 0.01 * phi["truth"])
    assert np.mean(np.abs(z) < 3) >= 0.9, phi


def test_the_tracking_floor_is_the_speed_of_grains_at_rest(tmp_path):
    sim = simulate_tracks(
        lambda r: np.zeros_like(r), R_i=R_I, R_o=R_O, d=D, dv=0.0, phi=0.8, frames=400,
        frame_rate=100.0, pixel_size=PIXEL, noise_px=0.2, seed=4,
    )  # fmt: skip
    # grains at rest: the inner wall's sense cannot be measured, the speeds are noise
    cell = load_cell(cell_file(tmp_path, sim))
    prof = make_profiles(check_tracks(sim.tracks), cell, linked=False)
    rms = float(np.sqrt(np.mean(prof.table["v"] ** 2)))
    floor = prof.tracking["floor"]
    # N grains at rest over T frames: sqrt(2 / N) sigma f / T, the noise telescoping
    # along each grain's whole record (grains near a ring edge must not switch rings)
    n = np.histogram(sim.radii[0], prof.edges)[0]
    implied = float(np.median(np.sqrt(2 / n[n > 0]) * sim.sigma * 100.0 / 400))
    print(f"floor {floor:.3g} m/s, implied {implied:.3g}, rms speed at rest {rms:.3g} m/s")
    assert 0.8 < floor / implied < 1.25
    assert 0.7 < floor / rms < 1.4
    assert prof.tracking["positional_noise"] == pytest.approx(sim.sigma, rel=0.2)


def test_the_centre_is_found_from_circular_tracks(sims):
    sim = sims[0]
    xc, yc = fit_centre(check_tracks(sim.tracks))
    assert np.hypot(xc - sim.centre[0], yc - sim.centre[1]) < 1.0  # pixels: d / 80


def test_profiles_cli_writes_a_valid_dataset_atomically(sims, tmp_path, capsys):
    sim = sims[1]
    tracks = tmp_path / "tracks.parquet"
    sim.tracks.to_parquet(tracks)
    cell = cell_file(tmp_path, sim, centre="fit")
    out = tmp_path / "data" / "glass-from-tracks"
    assert main(["profiles", str(tracks), "--cell", str(cell), "--out", str(out)]) == 0
    ds = load_dataset(out)
    assert ds.tracking_floor > 0 and ds.has("phi") and ds.has("dv")
    assert "centre fitted" in capsys.readouterr().err
    assert main(["validate", str(out)]) == 0
    # nothing is overwritten, and a wrong folder name is refused
    assert main(["profiles", str(tracks), "--cell", str(cell), "--out", str(out)]) == 1
    assert f"dataset folder {out}: already exists" in capsys.readouterr().err
    assert main(["profiles", str(tracks), "--cell", str(cell), "--out", str(tmp_path / "x")]) == 1
    err = capsys.readouterr().err
    assert "dataset folder" in err and "named after the dataset" in err and "--out" not in err
    assert sorted(p.name for p in (tmp_path / "data").iterdir()) == ["glass-from-tracks"]


def test_positions_without_identities_are_linked_by_trackpy(tmp_path):
    sim = simulate_tracks(
        speed, R_i=R_I, R_o=R_O, d=D, dv=fluctuation, frames=300, frame_rate=1000.0,
        pixel_size=PIXEL, noise_px=0.1, max_grains=300, seed=5,
    )  # fmt: skip
    tracks = tmp_path / "positions.csv"
    sim.tracks.drop(columns="particle").to_csv(tracks, index=False)
    # the wall moves 0.075 d per frame at 1000 frames per second: linkable
    cell = cell_file(tmp_path, sim, frame_rate=1000.0)
    text = cell.read_text().replace("[profile]", "")
    cell.write_text(text + "\n[profile]\nmin_samples = 50\nmin_blocks = 5\nring_width = 1.0\n")
    out = tmp_path / "glass-from-tracks"
    assert main(["profiles", str(tracks), "--cell", str(cell), "--out", str(out)]) == 0
    ds = load_dataset(out)
    np.testing.assert_allclose(np.log(ds.v[:5]), np.log(speed(ds.r[:5])), atol=0.1)


# --------------------------------------------------------------------------- bad input


def small_tracks():
    return pd.DataFrame({"frame": [0, 0, 1, 1], "x": [1.0, 2.0, 1.1, 2.1], "y": [1.0] * 4})


def test_missing_columns_and_nans_are_named(tmp_path):
    path = tmp_path / "t.csv"
    small_tracks().drop(columns="y").to_csv(path, index=False)
    with pytest.raises(TracksError, match=r"t.csv: header: missing column\(s\) y"):
        load_tracks(path)
    bad = small_tracks()
    bad.loc[2, "x"] = np.nan
    bad.to_csv(path, index=False)
    with pytest.raises(TracksError, match=r"column x: 1 empty, NaN .* row\(s\) 4"):
        load_tracks(path)


def test_frames_out_of_order_are_refused(tmp_path):
    path = tmp_path / "t.csv"
    small_tracks().iloc[[2, 3, 0, 1]].to_csv(path, index=False)
    with pytest.raises(TracksError, match=r"row 4, column frame: frame 0 after frame 1"):
        load_tracks(path)
    dup = small_tracks().assign(particle=[1, 1, 1, 2])
    with pytest.raises(TracksError, match=r"particle 1 appears twice in frame 0"):
        check_tracks(dup)


def test_a_wrong_centre_or_scale_is_named(sims, tmp_path):
    sim = sims[0]
    df = check_tracks(sim.tracks)
    # a centre outside the positions
    cell = load_cell(cell_file(tmp_path, sim, centre=[-5000.0, 10.0]))
    with pytest.raises(TracksError, match=r"tracks.centre: .* lies outside the positions"):
        make_profiles(df, cell, linked=False)
    # a centre off by a few grains: positions outside the annulus, counted
    off = (sim.centre[0] + 200.0, sim.centre[1])
    cell = load_cell(cell_file(tmp_path, sim, centre=list(off)))
    with pytest.raises(TracksError, match=r"positions \(\d+%\) lie outside the annulus"):
        make_profiles(df, cell, linked=False)
    # a centre off by a quarter grain: the tracks say where they circle
    off = (sim.centre[0] + 20.0, sim.centre[1])
    cell = load_cell(cell_file(tmp_path, sim, centre=list(off)))
    with pytest.raises(TracksError, match=r"tracks.centre: the tracks circle about \(204[01]"):
        make_profiles(df, cell, linked=False)
    # the frame rate of a different camera: grains far faster than the wall
    cell = load_cell(cell_file(tmp_path, sim, frame_rate=10000.0))
    with pytest.raises(TracksError, match=r"times the wall speed .* pixels read as metres"):
        make_profiles(df, cell, linked=False)
    # pixels given as metres, or a pixel size 10x off: the scale is named, not the centre
    for given, ask in (("m", "are the positions in pixels"), (10 * PIXEL, "is pixel_size")):
        cell = load_cell(cell_file(tmp_path, sim, pixel_size=given))
        with pytest.raises(TracksError, match=r"tracks.pixel_size: ") as err:
            make_profiles(df, cell, linked=False)
        assert ask in str(err.value)
        low, high = re.search(r"(\S+) to (\S+) m per pixel would fit", str(err.value)).groups()
        assert float(low) <= PIXEL <= float(high)


def test_a_camera_that_sees_part_of_the_cell_needs_its_field(sims, tmp_path):
    sim = sims[0]
    x_cut = sim.centre[0] - 300.0  # the camera misses a sector of every ring
    part = sim.tracks[sim.tracks["x"] > x_cut].reset_index(drop=True)
    df = check_tracks(part)
    cell = load_cell(cell_file(tmp_path, sim))
    with pytest.raises(TracksError, match=r"tracks.field: .* part of the circle"):
        make_profiles(df, cell, linked=False)
    image = 2 * sim.centre[0]
    cell = load_cell(cell_file(tmp_path, sim, field=[x_cut, image, 0.0, image]))
    prof = make_profiles(df, cell, linked=False)
    edges = prof.edges
    assert edges[0] == pytest.approx(prof.tracking["ring_start"])
    ring = np.searchsorted(edges, prof.table["r"], side="right") - 1
    truth = sim.packing(edges)[ring]
    rel = (prof.table["phi"] / truth - 1).dropna()
    # the field's share of each ring is taken out: phi of the whole ring, to a few %
    assert np.median(np.abs(rel)) < 0.05, rel.to_numpy()


@pytest.mark.parametrize("uneven", [False, True])
def test_a_grains_area_is_shared_among_the_rings_it_overlaps(uneven):
    edges = ring_edges(R_I, R_O, D, 0.5)
    area = np.pi * D * D / 4
    rng = np.random.default_rng(2)
    if uneven:  # edges moved out of layers: rings from 0.2 to 1.8 widths
        edges[1:-1] += rng.uniform(-0.4, 0.4, edges.size - 2) * (edges[1] - edges[0])
    r = np.r_[rng.uniform(R_I + D, R_O - D, 6), edges[0] - D / 4, edges[-1] + D / 4]
    ring, share = ring_overlap(r, edges, area)
    np.testing.assert_allclose(share[:6].sum(axis=1), 1.0, atol=1e-12)
    # against points drawn in the disk, radii measured in the annulus
    u = rng.random((2, 400_000))
    for j, rj in enumerate(r):
        x = rj + D / 2 * np.sqrt(u[0]) * np.cos(2 * np.pi * u[1])
        y = D / 2 * np.sqrt(u[0]) * np.sin(2 * np.pi * u[1])
        k = np.searchsorted(edges, np.hypot(x, y), side="right") - 1
        k = np.where((k >= 0) & (k < edges.size - 1), k, -999)
        expected = [np.mean(k == ring_k) for ring_k in ring[j]]
        # the strips leave out the edges' curvature (sagitta a^2 / 2r, 1% of a grain)
        np.testing.assert_allclose(share[j], expected, atol=0.006)
    if not uneven:
        # a ring half a grain wide about a layer of centres holds 0.609 of each grain
        one = ring_overlap([edges[0] + D / 4], edges, area)[1]
        assert one.max() == pytest.approx((np.arcsin(0.5) + 0.5 * np.sqrt(0.75)) * 2 / np.pi)


def test_ring_edges_move_out_of_layers_and_stay_in_a_random_packing():
    edges = ring_edges(R_I, R_O, D, 0.5)
    rng = np.random.default_rng(4)
    # rows 0.87 d apart (hexagonal) with a rattle of 0.03 d: several sit on an edge
    rows = R_I + D / 2 + D * np.sqrt(3) / 2 * np.arange(14)
    r = rng.choice(rows, 200_000) + 0.03 * D * rng.standard_normal(200_000)
    moved = edges_between_layers(edges, r, D, frames=100)  # 2000 grains
    assert moved[0] == edges[0] and moved[-1] == edges[-1] and np.all(np.diff(moved) > 0)
    on_edge = np.abs(edges[:, None] - rows[None, :]).min(axis=1) < 0.1 * D
    assert on_edge[1:-1].sum() >= 3
    # every layer whole: no edge within 0.12 d of a row, the rest of the edges unmoved
    assert np.abs(moved[:, None] - rows[None, :]).min() > 0.12 * D
    far = np.abs(edges[:, None] - rows[None, :]).min(axis=1) > 0.25 * D
    np.testing.assert_array_equal(moved[far], edges[far])
    # grains spread at random, many or few (their Poisson gaps are no layers): no moves
    for grains in (3000, 300, 100):
        r = np.sqrt(rng.uniform(R_I**2, R_O**2, grains))
        np.testing.assert_array_equal(edges_between_layers(edges, r, D), edges)
    # ... nor where the walls keep centres half a grain away (no grain there is no gap)
    for _ in range(20):
        r = np.sqrt(rng.uniform((R_I + D / 2) ** 2, (R_O - D / 2) ** 2, 10_000))
        np.testing.assert_array_equal(edges_between_layers(edges, r, D), edges)
    # the same rows of only 100 grains cannot be told from grains at random
    r = rng.choice(rows, 100) + 0.03 * D * rng.standard_normal(100)
    np.testing.assert_array_equal(edges_between_layers(edges, r, D), edges)


def test_a_layered_simulation_keeps_its_rows_and_gives_phi(tmp_path):
    sim = simulate_tracks(
        speed, R_i=R_I, R_o=R_O, d=D, dv=fluctuation, phi=0.8, frames=600, frame_rate=100.0,
        pixel_size=PIXEL, noise_px=0.1, layered=True, shared=0.5, rattle=0.05, max_grains=900,
        seed=3,
    )  # fmt: skip
    rows = R_I + D / 2 + D * np.sqrt(3) / 2 * np.arange(20)
    off = np.abs(sim.radii[..., None] - rows).min(axis=-1)
    assert np.quantile(off, 0.999) < 0.25 * D
    prof = make_profiles(check_tracks(sim.tracks), load_cell(cell_file(tmp_path, sim)),
                         linked=False)  # fmt: skip
    assert prof.table["phi"].notna().all(), prof.messages
    # one ring per row: the rows 0.87 d apart sit on ring edges, which move into the gaps
    r = prof.table["r"].to_numpy()
    assert np.abs(r[:, None] - rows[None, :]).min(axis=1).max() < D / 20
    assert np.diff(r).min() > D / 2
    assert any("moved into the gaps between layers" in m for m in prof.messages)
    # a rattle filling the cage (a twentieth of a grain over 3 frames) looks like detection noise
    # at lags 1 and 2: said, and a measured noise given in the cell file is used instead
    assert any("positional noise" in m and "uncertain" in m for m in prof.messages)
    # that noise is only an upper bound: nothing is subtracted with it, so delta_v is left
    # out with a note
    assert prof.table["dv"].isna().all()
    assert any("delta_v left out in all" in m for m in prof.messages)
    given = make_profiles(
        check_tracks(sim.tracks), load_cell(cell_file(tmp_path, sim, positional_noise=sim.sigma)),
        linked=False,
    )  # fmt: skip
    assert given.tracking["positional_noise"] == sim.sigma
    assert given.tracking["floor"] < prof.tracking["floor"] / 5
    t = given.table.dropna(subset=["dv"])
    z = (t["dv"] - fluctuation(t["r"])) / t["dv_se"]
    assert len(z) >= 8 and np.mean(np.abs(z) < 1.645) >= 0.8, z.to_numpy()


def test_the_fluctuations_correlation_time_is_seen_through_the_positional_noise():
    from bayes_rheo.tracks.blocks import _tau_signal

    # a ring's mean speed per frame: fluctuations correlated over tau_int = 10 frames and
    # a positional noise whose displacements telescope (-s^2/n at lag 1), its variance
    # twice the fluctuations' in the ring mean
    rng = np.random.default_rng(7)
    T, n, rho = 20_000, 40, np.exp(-1 / 5)
    signal = np.zeros(T)
    for t in range(1, T):
        signal[t] = rho * signal[t - 1] + np.sqrt(1 - rho**2) * rng.standard_normal()
    s = np.sqrt(n)  # per-sample noise speed
    e = rng.standard_normal((T + 1, n)) * s
    means = signal + (e[1:] - e[:-1]).mean(axis=1)
    tau = _tau_signal(means, np.full(T, n), s)
    assert tau == pytest.approx((1 + rho) / (1 - rho), rel=0.25)
    # read without the noise's share, the series looks all but uncorrelated
    assert _tau_signal(means, np.full(T, n), 0.0) < 0.5 * tau
    # noise alone: unmeasurable, left to the rings that can tell
    assert np.isnan(_tau_signal((e[1:] - e[:-1]).mean(axis=1), np.full(T, n), s))


def test_sparse_grains_at_rest_are_not_taken_for_a_field_limit(tmp_path):
    # a dozen grains per ring at random angles leave wide empty arcs by chance, and
    # grains at rest fit any centre: neither is refused
    for seed in range(10):
        sim = simulate_tracks(
            lambda r: np.zeros_like(r), R_i=R_I, R_o=R_O, d=D, dv=0.0, phi=0.8, frames=60,
            frame_rate=100.0, pixel_size=PIXEL, noise_px=0.2, max_grains=300, seed=seed,
        )  # fmt: skip
        make_profiles(check_tracks(sim.tracks), load_cell(cell_file(tmp_path, sim)),
                      linked=False)  # fmt: skip


def test_a_cell_file_reports_every_problem(tmp_path):
    path = tmp_path / "cell.toml"
    doc = meta()
    doc["cell"]["R_o"] = 0.01
    text = to_toml(doc) + '\n[tracks]\nframe_rate = -1.0\ncentre = "middle"\ncolour = 1.0\n'
    path.write_text(text)
    with pytest.raises(TracksError) as err:
        load_cell(path)
    message = str(err.value)
    for part in ("tracks.pixel_size", "tracks.frame_rate", "tracks.centre", "tracks.colour",
                 "cell.R_o"):  # fmt: skip
        assert part in message, message


@pytest.mark.slow
def test_tracks_to_profiles_to_fit_recovers_mu_s_and_a(tmp_path):
    import arviz as az

    from bayes_rheo.inference.fit import fit
    from bayes_rheo.io.spec import load_spec

    sim = simulate_tracks(
        speed, R_i=R_I, R_o=R_O, d=D, dv=fluctuation, phi=0.8, frames=3000,
        frame_rate=100.0, pixel_size=PIXEL, noise_px=0.1, missing=0.02, seed=11,
    )  # fmt: skip
    tracks = tmp_path / "tracks.csv"
    sim.tracks.to_csv(tracks, index=False)
    doc = meta()
    tau_o = float(ph.shear_stress(R_O, R_i=R_I, S0=FLOW["S0"], tau0=FLOW["tau0"], r0=FLOW["r0"]))
    doc["stress"] |= {"tau_o": tau_o, "tau_o_se": 0.1 * tau_o, "tau_i": 546.0, "tau_i_se": 27.0}
    doc["slow_run"] = {"mu_s": 0.21, "mu_s_se": 0.01}
    cell = tmp_path / "cell.toml"
    cell.write_text(
        to_toml(doc) + f'\n[tracks]\npixel_size = {PIXEL}\nframe_rate = 100.0\ncentre = "fit"\n'
        f"grain_area = {sim.grain_area}\n"
    )
    out = tmp_path / "glass-from-tracks"
    assert main(["profiles", str(tracks), "--cell", str(cell), "--out", str(out)]) == 0
    dt = fit(
        [load_dataset(out)], load_spec(), seed=1, progress="quiet", posterior_predictive=False
    )
    table = az.summary(dt, var_names=["mu_s", "A", "b"], ci_kind="hdi", ci_prob=0.94)
    print(table)
    for name in ("mu_s", "A"):
        lo, hi = table.loc[f"{name}[glass-circle]", ["hdi94_lb", "hdi94_ub"]]
        assert lo <= FLOW[name] <= hi, (name, lo, FLOW[name], hi)


def test_the_dataset_format_checks_the_tracking_table(sims, tmp_path):
    from bayes_rheo.io.datasets import DatasetError

    sim = sims[2]
    tracks = tmp_path / "tracks.csv"
    sim.tracks.to_csv(tracks, index=False)
    out = tmp_path / "glass-from-tracks"
    assert main(["profiles", str(tracks), "--cell", str(cell_file(tmp_path, sim)), "--out",
                 str(out)]) == 0  # fmt: skip
    meta = out / "meta.toml"
    meta.write_text(meta.read_text().replace("[tracking]\nfloor = ", "[tracking]\nfloor = -"))
    with pytest.raises(DatasetError, match=r"tracking.floor: floor = -.* m/s is not positive"):
        load_dataset(out)


def test_block_means_read_a_correlated_series_short_by_the_share_expected():
    from bayes_rheo.tracks.blocks import _block_mean_se, _block_variance_share

    # AR(1) series with an integrated autocorrelation time of 20 frames, cut into blocks
    # four of those long: the batch-means variance falls short of the mean's true variance
    rng = np.random.default_rng(3)
    series, T, tau, frames = 3000, 1600, 20.0, 80
    rho = (tau - 1) / (tau + 1)
    x = np.empty((series, T))
    x[:, 0] = rng.standard_normal(series)
    for t in range(1, T):
        x[:, t] = rho * x[:, t - 1] + np.sqrt(1 - rho**2) * rng.standard_normal(series)
    blocks = np.arange(T) // frames
    read = np.array([_block_mean_se(row, blocks, 4)[1] ** 2 for row in x])
    share = _block_variance_share(tau, frames)
    assert 0.8 < share < 0.93
    assert read.mean() / x.mean(axis=1).var() == pytest.approx(share, rel=0.07)
    # uncorrelated samples: block means see it all
    assert _block_variance_share(1.0, frames) == 1.0


def test_delta_v_is_reported_at_the_rings_radius():
    from bayes_rheo.tracks.speeds import _fluctuation_at_ring_radius

    # delta_v = exp(k r): a ring's RMS over samples spread evenly across it reads high
    k, width = 300.0, 0.002
    centres = 0.05 + width * (0.5 + np.arange(12))
    offsets = [np.linspace(-width / 2, width / 2, 2001) for _ in centres]
    rows = []
    for r, x in zip(centres, offsets, strict=True):
        rms = np.sqrt(np.mean(np.exp(2 * k * (r + x))))
        rows.append({"r": r, "dv": rms, "dv_se": 0.01 * rms})
    assert rows[5]["dv"] / np.exp(k * centres[5]) > 1.01
    _fluctuation_at_ring_radius(rows, offsets)
    got = np.array([row["dv"] for row in rows])
    np.testing.assert_allclose(got, np.exp(k * centres), rtol=2e-3)
