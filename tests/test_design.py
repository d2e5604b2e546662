"""Experiment design: the candidate format, the rate-controlled operating point, the
Fisher information's sensitivities against finite differences, and the ranking."""

import dataclasses
import json

import numpy as np
import pytest
import xarray as xr

from bayes_rheo.analysis.design import COORDS, design, sensitivities
from bayes_rheo.cli import main
from bayes_rheo.forward import kernel
from bayes_rheo.inference.fit import _result_attrs
from bayes_rheo.io.candidates import CandidateError, load_candidates
from bayes_rheo.io.datasets import load_datasets
from bayes_rheo.io.resources import BUNDLED_DATA
from bayes_rheo.io.results import datasets_group, save
from bayes_rheo.io.spec import MODELS, load_spec
from bayes_rheo.problem.operating import operating_point, reference_cell

CELL = "acrylic-circle-10kPa"


def _posterior(b=1.1, g_i=0.05, b_sd=0.3):
    """A posterior about the simulator's truth for the acrylic circles (two draws' spread).

    ``b`` and ``b_sd`` are the median and log sd of b's draws, ``g_i`` the median of the
    latent inner walls' fluidity [U / d]; every other draw is the same whatever they are
    (one seeded stream).
    """
    datasets = load_datasets([BUNDLED_DATA / CELL, BUNDLED_DATA / "acrylic-circle-7.5kPa"])
    rng = np.random.default_rng(1)
    shape = (2, 200)

    def lognormal(median, sd, *extra):
        return median * np.exp(sd * rng.standard_normal((*shape, *extra)))

    names = [ds.name for ds in datasets]
    post = xr.Dataset(
        {
            "mu_s": (("chain", "draw", "particle"), lognormal(0.24, 0.03, 1)),
            "A": (("chain", "draw", "particle"), lognormal(0.30, 0.03, 1)),
            "b": (("chain", "draw", "particle"), lognormal(b, b_sd, 1)),
            "tau0_over_P": (("chain", "draw", "dataset"), lognormal(0.03, 0.1, 2)),
            "r0_over_d": (("chain", "draw", "dataset"), lognormal(3.0, 0.1, 2)),
            "g_i_d_over_U": (("chain", "draw", "latent_wall"), lognormal(g_i, 0.1, 2)),
            "g_o_d_over_U": (("chain", "draw", "dataset"), lognormal(5e-6, 0.3, 2)),
            "log_v_extra_sd": (("chain", "draw", "dataset"), lognormal(0.02, 0.2, 2)),
            "v_floor": (("chain", "draw", "dataset"), lognormal(2e-7, 0.1, 2)),
        },
        coords={"particle": ["acrylic-circle"], "dataset": names, "latent_wall": names},
    )
    dt = xr.DataTree.from_dict({"posterior": post})
    dt["datasets"] = xr.DataTree(datasets_group(datasets))
    dt.attrs.update(_result_attrs(datasets, load_spec(), seed=0, wall=0.0))
    return dt


@pytest.fixture(scope="module")
def result():
    """A posterior about the simulator's truth for the acrylic circles (two draws' spread)."""
    return _posterior()


def test_the_shipped_candidates_expand_their_grid():
    cands = load_candidates(MODELS / "candidates.toml")
    assert len(cands) == 22 and len({c.label for c in cands}) == 22
    grid = [c for c in cands if c.particle == "acrylic-circle"]
    assert {c.P for c in grid} == {2500.0, 5000.0, 10000.0}
    assert {c.speed_unit for c in grid} == {"d/s"}
    new = next(c for c in cands if c.particle is None)
    assert new.shape == {"pentagon": 1.0} and new.material == "ps3"


def test_a_bad_candidate_file_names_every_field(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text(
        "[[candidate]]\nparticle = 'acrylic-circle'\nshape = { circle = 1.0 }\nP = 5000.0\n"
        "wall_speed = 0.01\n\n"
        "[[grid]]\nparticle = 'acrylic-circle'\nP = [5000.0, -1.0]\nwall_speed_over_d = [1.0]\n"
        "speed = 3\n"
    )
    with pytest.raises(CandidateError) as err:
        load_candidates(bad)
    lines = str(err.value).splitlines()
    assert all(line.startswith(f"{bad}: ") for line in lines)
    text = str(err.value)
    assert "candidate[0]: give either particle or shape and material" in text
    assert "grid[0].speed: unknown key" in text
    bad.write_text("[[candidate]]\nparticle = 'x'\nP = 5000.0\n")
    with pytest.raises(CandidateError, match=r"candidate\[0\]: give one of wall_speed"):
        load_candidates(bad)
    # stress controlled: a wall stress that yields the wall, the cell's speed by default
    bad.write_text("[[candidate]]\nparticle = 'x'\nP = 5000.0\nwall_ratio = 0.9\n")
    with pytest.raises(CandidateError, match=r"candidate\[0\]\.wall_ratio: .*greater than 1"):
        load_candidates(bad)
    bad.write_text("[[candidate]]\nparticle = 'x'\nP = 5000.0\nwall_ratio = 1.3\n")
    (cand,) = load_candidates(bad)
    assert cand.wall_ratio == 1.3 and cand.wall_speed is None and "wall stress 1.3" in cand.label


@pytest.mark.parametrize(("U_over_d", "local_wall"), [(1.0, False), (30.0, True)])
def test_the_run_is_rate_controlled_and_its_sensitivities_match_finite_differences(
    result, U_over_d, local_wall
):
    spec = load_spec()
    post = result["posterior"]
    ds = load_datasets([BUNDLED_DATA / CELL])[0]
    idx = np.arange(0, 400, 20)
    ref = dataclasses.replace(reference_cell(post, ds, idx), local_wall=local_wall)
    theta = np.column_stack(
        [post[p].stack(s=("chain", "draw")).values[0, idx] for p in ("mu_s", "A", "b")]
    )
    U = U_over_d * ds.d
    op = operating_point(theta, ref, spec, 5000.0, U)
    params, local, logv, jac, solved = op.params, op.local, op.logv, op.jac, op.solved
    assert solved.all()
    np.testing.assert_allclose(logv[:, 0], np.log(ref.slip * U), atol=1e-3)
    # a wall whose reference yields sits at its local fluidity; a creeping one does not
    assert local.all() if local_wall else not local.any()
    J = sensitivities(params, local, jac)
    # finite differences of log v at the rings in log coordinates, with the wall rule
    from bayes_rheo.forward import physics as ph
    from bayes_rheo.problem.operating import run_layout as _layout

    rings = ds.r[(ds.r > ds.R_i) & (ds.r < ds.R_o)]
    layout, offsets, r_eval = _layout(ds, spec, len(idx), rings)

    def log_v(p):
        p = p.copy()
        T = ph.microscopic_time(ds.d, ds.rho, p[:, 0])
        g_loc = ph.local_fluidity(p[:, 1] / p[:, 0], mu_s=p[:, 4], b=p[:, 6], T=T)
        p[:, 7] = np.where(local, g_loc, p[:, 7])
        return kernel.log_speed_batch(p, layout, offsets, r_eval)[0].reshape(len(idx), -1)

    eps = 1e-5
    for k, coord in enumerate(COORDS):
        col = kernel.PARAMS.index(coord)
        up, down = params.copy(), params.copy()
        up[:, col] *= np.exp(eps)
        down[:, col] *= np.exp(-eps)
        fd = (log_v(up) - log_v(down)) / (2 * eps)
        scale = np.abs(J[:, :, k]).max() + 1e-6
        np.testing.assert_allclose(J[:, :, k], fd, atol=1e-4 * scale + 1e-7, err_msg=coord)


def test_every_operating_point_is_found_and_the_cell_reaches_the_continuous_one(result):
    from bayes_rheo.problem.operating import (
        RATIO_SCAN,
        continuation_path,
        operating_points,
    )
    from bayes_rheo.problem.operating import first_ring_misfit as _first_ring_misfit
    from bayes_rheo.problem.operating import run_inputs as _run

    spec = load_spec()
    post = result["posterior"]
    ds = load_datasets([BUNDLED_DATA / CELL])[0]
    idx = np.arange(0, 400, 40)
    theta = np.column_stack(
        [post[p].stack(s=("chain", "draw")).values[0, idx] for p in ("mu_s", "A", "b")]
    )
    # a fluid creeping wall: the reference run sits below yield, and at a fast wall a
    # yielded point (the wall at its local fluidity) exists beside the creeping one
    ref = reference_cell(post, ds, idx)
    ref = dataclasses.replace(
        ref, slip=0.5, draws=ref.draws | {"g_i_d_over_U": np.full(idx.size, 2.0), "S0": None}
    )
    U = 30.0 * ds.d
    run = _run(theta, ref, 5000.0, U)
    pts = operating_points(run, ref, spec)
    assert (pts.count == 2).all() and pts.stable[:, :2].all()
    # each is a root, and a dense scan finds no other: the sign changes of the misfit on
    # 2000 ratios, less the drop where the wall yields (no root: the misfit jumps)
    for k in range(idx.size):
        rows = np.full(2, k)
        assert np.abs(_first_ring_misfit(run, ref, spec, rows, pts.ratio[k, :2])).max() < 1e-3
        dense = np.geomspace(RATIO_SCAN[0], RATIO_SCAN[-1], 2000)
        f = _first_ring_misfit(run, ref, spec, np.full(dense.size, k), dense)
        up = np.flatnonzero((f[:-1] < 0) & (f[1:] > 0))
        assert up.size == 2
        assert ((dense[up] <= pts.ratio[k, :2]) & (pts.ratio[k, :2] <= dense[up + 1])).all()
    below = pts.ratio[:, 0] < 1.0
    assert below.all() and not pts.local[:, 0].any() and pts.local[:, 1].all()
    # the cell reaches the creeping point: continuous with the reference run as the
    # wall speed rises (below yield the latent wall's flow scales with U / d)
    op = operating_point(theta, ref, spec, 5000.0, U)
    assert op.solved.all() and not op.local.any() and op.other_local.all()
    np.testing.assert_allclose(op.params[:, 1] / (theta[:, 0] * 5000.0), pts.ratio[:, 0])
    assert (op.stable_points == 2).all()
    # stress controlled: one point, the wall at its local fluidity
    op = operating_point(theta, ref, spec, 5000.0, U, wall_ratio=1.3)
    assert op.solved.all() and op.local.all() and (op.points == 1).all()
    np.testing.assert_allclose(op.params[:, 1], 1.3 * theta[:, 0] * 5000.0)
    path = continuation_path(10000.0, 0.011, 2500.0, 0.9)
    assert path[-1] == (2500.0, 0.9)
    steps = np.log(np.array([(10000.0, 0.011), *path]))
    assert np.abs(np.diff(steps, axis=0)).max() <= np.log(2.0) + 1e-12
    assert continuation_path(5000.0, 0.01, 5000.0, 0.01) == [(5000.0, 0.01)]


def test_the_fit_rule_call_probability_matches_its_monte_carlo():
    from bayes_rheo.problem.observation import local_call_probability, wall_b_needed

    rng = np.random.default_rng(4)
    mu_w, mu_s, I_w, b_max = 0.27, 0.25, 0.004, 8.0
    for mu_w_se, mu_s_se in ((0.01, 0.01), (0.002, 0.0)):
        p = float(local_call_probability(mu_w, mu_w_se, mu_s, mu_s_se, I_w, b_max))
        n = 200_000
        need = wall_b_needed(
            mu_w + mu_w_se * rng.standard_normal(n), mu_s + mu_s_se * rng.standard_normal(n), I_w
        )
        mc = np.mean((need > 0) & (need <= b_max))
        assert abs(p - mc) < 4 * np.sqrt(mc * (1 - mc) / n) + 1e-4, (p, mc)


def test_faster_walls_rank_higher_for_b_and_no_run_loses_information(result):
    cands = [c for c in load_candidates(MODELS / "candidates.toml") if c.particle]
    rows = design(result, cands, target=("b",), n_draws=30)
    assert [r["rank"] for r in rows] == list(range(1, len(rows) + 1))
    assert all(r["draws_used"] == 30 for r in rows)
    for r in rows:
        for p in ("mu_s", "A", "b"):
            assert r[f"sd_predicted_{p}"] <= r[f"sd_now_{p}"] * (1 + 1e-9)
    by_speed = {}
    for r in rows:
        by_speed.setdefault(r["P"], []).append((r["wall_speed_over_d"], r["sd_predicted_b"]))
    for series in by_speed.values():
        sd = [s for _, s in sorted(series)]
        assert sd[-1] < sd[0]  # the fastest wall informs b most
    assert rows[0]["wall_speed_over_d"] == 100.0
    for r in rows:  # the probability that the fit's auto rule calls the wall local
        assert 0.0 <= r["fit_local_fraction"] <= 1.0
    # with the errors of the wall stress (5%) and of the slow run's mu_s the call is
    # uncertain near yield; it rises with the wall speed, to certain at 100 d/s
    by_P = {}
    for r in rows:
        by_P.setdefault(r["P"], []).append((r["wall_speed_over_d"], r["fit_local_fraction"]))
    for series in by_P.values():
        calls = [c for _, c in sorted(series)]
        assert np.all(np.diff(calls) >= 0) and calls[0] < 0.05 and calls[-1] > 0.99
    assert all(r["local_fraction"] == 0.0 and r["bistable_fraction"] == 0.0 for r in rows)
    json.dumps(rows)


def test_design_cli_writes_table_json_and_figure(result, tmp_path, capsys):
    path = tmp_path / "fit.nc"
    save(result, path)
    cands = tmp_path / "c.toml"
    cands.write_text(
        "[[grid]]\nparticle = 'acrylic-circle'\nP = [5000.0]\nwall_speed_over_d = [1.0, 30.0]\n"
    )
    fig = tmp_path / "design.png"
    code = main(
        ["design", str(path), "--candidates", str(cands), "--format", "json", "--draws", "20",
         "--plot", str(fig)]
    )  # fmt: skip
    assert code == 0 and fig.stat().st_size > 10_000
    out = json.loads(capsys.readouterr().out)
    assert out["target"] == ["b"] and len(out["candidates"]) == 2
    bad = tmp_path / "bad.toml"
    bad.write_text("[[grid]]\nparticle = 'nope'\nP = [5000.0]\nwall_speed = [0.01]\n")
    assert main(["design", str(path), "--candidates", str(bad)]) != 0
    assert "'nope' is not in the fit" in capsys.readouterr().err


def test_a_candidate_run_simulates_at_the_designed_operating_point(result, tmp_path):
    from bayes_rheo import simulate
    from bayes_rheo.io.candidates import Candidate

    cand = Candidate("fast", "acrylic-circle", None, None, CELL, 5000.0, 30.0, "d/s")
    sim = simulate.candidate_run(result, cand, draw=7, seed=2, name="fast")
    sim.write(tmp_path / "fast")
    ds = load_datasets([tmp_path / "fast"])[0]
    ref = load_datasets([BUNDLED_DATA / CELL])[0]
    assert ds.wall_speed == pytest.approx(30.0 * ref.d) and ds.P == pytest.approx(5000, rel=0.1)
    post = result["posterior"].to_dataset().stack(s=("chain", "draw"))
    assert sim.truth["b"] == pytest.approx(float(post["b"].values[0, 7]))
    # rate controlled at the reference slip: the first ring at slip * U (5% noise)
    slip = ref.v[0] / ref.wall_speed
    assert ds.v[0] == pytest.approx(slip * ds.wall_speed, rel=0.2)


def test_a_new_type_needs_a_hierarchy_to_predict_from(result):
    from bayes_rheo.io.candidates import Candidate

    # two independently fitted types (no population, no effects): nothing to predict from
    post = result["posterior"].to_dataset()
    two = xr.concat(
        [post[["mu_s", "A", "b"]], post[["mu_s", "A", "b"]].assign_coords(particle=["other"])],
        dim="particle",
    )
    dt = result.copy()
    dt["posterior"] = post.drop_vars(["mu_s", "A", "b", "particle"]).merge(two)
    new = Candidate("new", None, {"pentagon": 1.0}, "acrylic", CELL, 5000.0, 1.0, "d/s", "c.toml")
    with pytest.raises(CandidateError, match=r"c.toml: candidate 'new': a new shape x material"):
        design(dt, [new])


def test_the_inner_wall_follows_one_law_below_and_past_yield():
    from bayes_rheo.forward import physics as ph
    from bayes_rheo.problem.operating import inner_wall_fluidity

    mu_s, b, T = 0.3, 1.2, 1e-3
    mu_w = np.array([0.25, 0.33, 0.45, 0.45, 0.45])
    g_lat = np.array([5.0, 1e9, 1e9, 1.0, np.inf])
    g_loc = ph.local_fluidity(mu_w, mu_s=mu_s, b=b, T=T)
    g, local = inner_wall_fluidity(mu_w, mu_s, b, T, g_lat)
    # below yield: its latent fluidity; past yield: the local one where that is lower
    assert list(local) == [False, True, True, False, True]
    np.testing.assert_allclose(g, [5.0, g_loc[1], g_loc[2], 1.0, g_loc[4]])
    # a transitional wall at a fraction f of its local fluidity, mu_w = mu_s + (b / f) I_w
    f = 0.2
    g_f, local_f = inner_wall_fluidity(mu_w, mu_s, b, T, np.inf, fraction=f)
    np.testing.assert_allclose(g_f[1:], f * g_loc[1:])
    I_w = mu_w * g_f * T
    np.testing.assert_allclose(mu_w[1:], mu_s + b / f * I_w[1:], rtol=1e-10)
    assert not local_f[0] and g_f[0] == np.inf


def test_the_elpd_difference_estimate_matches_the_gaussian_kl():
    from bayes_rheo.analysis.discriminate import RunPredictive, elpd_differences

    # each model's draws predict N(m_t, sigma^2) in 3 measurements, m_t ~ N(mu_k, tau^2):
    # the predictive is N(mu_k, tau^2 + sigma^2) and KL = 3 delta^2 / (2 (tau^2 + sigma^2))
    rng = np.random.default_rng(3)
    n, m, tau, sigma, delta = 200, 3, 0.02, 0.1, 0.1

    def model(mu):
        mean = mu + tau * rng.standard_normal((n, m))
        return RunPredictive(mean, np.full((n, m), sigma), np.zeros(n, dtype=bool))

    one, two, again = model(0.0), model(delta), model(0.0)
    eps = rng.standard_normal((n, 4, m))
    kl = m * delta**2 / (2 * (tau**2 + sigma**2))
    d1, se1, d2, se2 = elpd_differences(one, two, eps)
    for d, se in ((d1, se1), (d2, se2)):
        assert 0 < se < 0.2 * kl and abs(d - kl) < 3 * se, (d, se, kl)
    # the same predictive drawn twice: 0 within the se; the same draws: 0 exactly
    d1, se1, d2, se2 = elpd_differences(one, again, eps)
    assert abs(d1) < 3 * se1 and abs(d2) < 3 * se2 and se1 < 0.05
    assert elpd_differences(one, one, eps) == (0.0, 0.0, 0.0, 0.0)
    # swapping the models swaps the directions
    np.testing.assert_allclose(
        elpd_differences(two, one, eps),
        elpd_differences(one, two, eps)[2:] + elpd_differences(one, two, eps)[:2],
    )


@pytest.fixture(scope="module")
def fluid_walls():
    """Two fits that differ in b only, their inner walls fluid enough to creep below yield."""
    from bayes_rheo.io.results import StoredResult

    one, two = _posterior(1.1, 2.0, b_sd=0.05), _posterior(1.6, 2.0, b_sd=0.05)
    return StoredResult(one, "b=1.1"), StoredResult(two, "b=1.6")


def test_a_creeping_run_cannot_tell_b_apart_and_a_yielded_wall_can(fluid_walls):
    from bayes_rheo.analysis.discriminate import discriminate, run_verdict
    from bayes_rheo.io.candidates import Candidate

    slow = Candidate("creeping", "acrylic-circle", None, None, CELL, 5000.0, 0.3, "d/s")
    yielded = dataclasses.replace(slow, label="yielded", wall_speed=1.0, wall_ratio=1.3)
    one, two = fluid_walls
    rows = {r["label"]: r for r in discriminate(one, two, [slow, yielded], n_draws=20)}
    # below yield b does not enter the flow: the two predictives are the same draws
    c, y = rows["creeping"], rows["yielded"]
    assert c["local_fraction_1"] == 0.0 and c["draws_used"] == 20
    assert (c["elpd_diff_1"], c["se_1"], c["elpd_diff_2"], c["se_2"]) == (0.0, 0.0, 0.0, 0.0)
    assert c["tells_apart"] is False and c["verdict"] == "would not tell them apart"
    assert run_verdict(c | {"tells_apart": None, "draws_solved_2": 1}, ("1", "2")) == (
        "too few operating points under 2 (1 draws solved)"
    )
    # a wall at its local fluidity: b sets the speeds, each model wins on its own data
    assert y["local_fraction_1"] == 1.0 and y["draws_used"] == 20
    assert y["elpd_diff_1"] > y["se_1"] > 0 and y["elpd_diff_2"] > y["se_2"] > 0
    assert max(y["elpd_diff_1"] / y["se_1"], y["elpd_diff_2"] / y["se_2"]) > 2
    assert y["tells_apart"] is True and y["verdict"] == "tells them apart"
    assert (y["rank"], c["rank"]) == (1, 2)
    # swapping the models swaps the two directions (the same draws and noise)
    back = {r["label"]: r for r in discriminate(two, one, [slow, yielded], n_draws=20)}
    back = back["yielded"]
    assert back["elpd_diff_1"] == pytest.approx(y["elpd_diff_2"], rel=1e-12)
    assert back["elpd_diff_2"] == pytest.approx(y["elpd_diff_1"], rel=1e-12)


def test_design_against_a_rival_prints_the_elpd_ranking_and_refuses_other_data(
    fluid_walls, tmp_path, capsys
):
    from bayes_rheo.api import FitResult

    one, two = (tmp_path / "one.nc", tmp_path / "two.nc")
    save(fluid_walls[0].tree, one)
    save(fluid_walls[1].tree, two)
    cands = tmp_path / "c.toml"
    cands.write_text(
        "[[grid]]\nparticle = 'acrylic-circle'\nP = [5000.0]\nwall_speed_over_d = [0.3]\n"
    )
    args = ["design", str(one), "--candidates", str(cands), "--against", str(two)]
    assert main([*args, "--draws", "6", "--format", "json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["se_multiple"] == 2.0 and len(out["candidates"]) == 1
    assert out["candidates"][0]["elpd_diff_1"] == 0.0
    rep = FitResult(fluid_walls[0].tree).discriminate(cands, fluid_walls[1], draws=6)
    assert json.loads(rep.to_json())["candidates"] == out["candidates"]  # the file's draws
    assert list(rep.table["label"]) == ["acrylic-circle, 5 kPa, 0.3 d/s"]
    assert "would not tell them apart" in str(rep) and "expected elpd difference" in str(rep)
    # --target belongs to the information ranking
    assert main([*args, "--target", "A"]) != 0
    assert "--against ranks by the expected elpd difference" in capsys.readouterr().err
    # a rival fitted to other data is refused, naming it
    other = fluid_walls[1].tree.copy()
    datasets = load_datasets([BUNDLED_DATA / CELL])
    other["datasets"] = xr.DataTree(datasets_group(datasets))
    other.attrs.update(_result_attrs(datasets, load_spec(), seed=0, wall=0.0))
    save(other, tmp_path / "other.nc")
    args[-1] = str(tmp_path / "other.nc")
    assert main(args) != 0
    err = capsys.readouterr().err
    assert f"{tmp_path / 'other.nc'}: data_hash: expected a fit of the data of {one}" in err
