"""Simulator and CLI end to end."""

import shutil
from pathlib import Path

import numpy as np
import pytest

from bayes_rheo import simulate
from bayes_rheo.cli import main
from bayes_rheo.forward import physics as ph
from bayes_rheo.forward.grid import Grid
from bayes_rheo.io.resources import BUNDLED_DATA

TRUTH_KEYS = ("R_i", "R_o", "d", "rho", "P", "S0", "tau0", "r0", "mu_s", "A", "b", "g_i", "g_o")


def test_bundled_data_are_the_eight_of_table_1(bundled):
    names = {ds.name for ds in bundled}
    assert len(names) == 8
    by_particle = {}
    for ds in bundled:
        by_particle.setdefault(ds.particle, []).append(ds)
        assert ds.synthetic
    assert {k: len(v) for k, v in by_particle.items()} == {
        "acrylic-ellipse": 2,
        "acrylic-circle": 2,
        "acrylic-pentagon": 2,
        "vi3": 1,
        "vi4": 1,
    }
    vi3 = by_particle["vi3"][0]
    assert vi3.shape == {"circle": 0.6, "ellipse": 0.4}
    vi4 = by_particle["vi4"][0]
    assert vi4.tau_i is None and vi4.has("tau") and vi4.has("P")


def test_bundled_flows_are_rate_controlled_and_creeping(bundled):
    for ds in bundled:
        t = ds.truth
        grid = Grid.make(t["R_i"], t["R_o"], int(np.ceil(64 * (t["R_o"] - t["R_i"]) / t["d"])))
        sol = ph.solve_flow(grid=grid, **{k: t[k] for k in TRUTH_KEYS})
        v_first = sol.speed_at(ds.r[:1])[0]
        assert v_first == pytest.approx(t["slip"] * ds.wall_speed, rel=1e-8)
        mu_wall = t["S0"] / t["P"]
        # locally flowing at the wall: a first ring at 0.6 of 1.1 cm/s needs
        # mu(R_i) 8-19% above mu_s at Table 2's (A, b); see data/README.md
        assert 1.0 < mu_wall / t["mu_s"] < 1.2
        v = sol.speed_at(ds.r)
        assert v.max() / v[v > 0].min() > 1e4  # four-plus decades across the gap
        assert np.all(sol.I[:-1] < 1e-2)


def test_simulation_is_deterministic_and_matches_the_committed_files(capsys):
    assert main(["simulate", "--check"]) == 0
    a = simulate.simulate_all(simulate.load_scenario())
    b = simulate.simulate_all(simulate.load_scenario())
    for name in a:
        assert a[name].profiles.equals(b[name].profiles)


def test_simulate_writes_valid_datasets_and_figure(tmp_path, capsys):
    assert main(["simulate", "--out", str(tmp_path)]) == 0
    assert (tmp_path / "speed_profiles.png").stat().st_size > 10_000
    assert main(["validate", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert out.count("ok  ") == 8
    assert not list(tmp_path.rglob(".*"))  # no temporary files left behind


def test_validate_reports_problems_naming_file_and_row(tmp_path, capsys):
    src = BUNDLED_DATA / "acrylic-ellipse-10kPa"
    dst = tmp_path / "acrylic-ellipse-10kPa"
    shutil.copytree(src, dst)
    csv = dst / "profiles.csv"
    lines = csv.read_text().splitlines()
    fields = lines[3].split(",")
    fields[1] = "-1.0"  # v <= 0 in the third data row (file row 4)
    lines[3] = ",".join(fields)
    csv.write_text("\n".join(lines) + "\n")
    meta = dst / "meta.toml"
    meta.write_text(meta.read_text().replace("R_o = 0.27", "R_o = 27.0"))
    before = (csv.read_bytes(), meta.read_bytes())
    assert main(["validate", str(dst)]) == 1
    err = capsys.readouterr().err
    assert "profiles.csv: row 4" in err and "v" in err
    assert "meta.toml" in err and "R_o" in err
    assert (csv.read_bytes(), meta.read_bytes()) == before


def test_bad_flags_exit_with_usage_error(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["simulate", "--bogus"])
    assert exc.value.code == 2
    with pytest.raises(SystemExit):
        main(["nonsense"])


def test_rate_control_reports_impossible_targets():
    params = dict(
        R_i=0.1,
        R_o=0.27,
        d=0.0085,
        rho=1140.0,
        P=1e4,
        tau0=0.0,
        r0=0.02,
        mu_s=0.24,
        A=0.28,
        b=1.1,
        g_i=0.06,
        g_o=0.0,
    )
    with pytest.raises(ValueError, match="no S0"):
        simulate.rate_controlled_S0(100.0, 0.102, params)


def test_spec_file_is_the_one_in_the_repo():
    assert Path(simulate.DEFAULT_SPEC) == BUNDLED_DATA / "simulation.toml"


def test_input_errors_are_one_line_and_bugs_keep_their_traceback(monkeypatch, capsys, tmp_path):
    from bayes_rheo import cli
    from bayes_rheo.errors import InputError

    # an input error: one line naming the file, exit code 1
    assert main(["summary", str(tmp_path / "missing.nc")]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "missing.nc" in err
    not_a_result = tmp_path / "fit.nc"
    not_a_result.write_text("not NetCDF")
    assert main(["summary", str(not_a_result)]) == 1
    assert "not a bayes_rheo result" in capsys.readouterr().err

    # anything else raised inside a command is a bug: it is not turned into a message
    def broken(args):
        raise ValueError("an internal inconsistency")

    monkeypatch.setattr(cli, "_summary", broken)
    with pytest.raises(ValueError, match="internal inconsistency"):
        main(["summary", str(not_a_result)])
    assert not issubclass(ValueError, InputError)


def test_the_flowing_scenario_yields_at_the_wall_with_the_local_wall_fluidity(tmp_path):
    from bayes_rheo.forward import physics as ph
    from bayes_rheo.io.datasets import load_dataset

    spec = simulate.load_scenario(BUNDLED_DATA / "flowing.toml")
    sims = simulate.simulate_all(spec)
    assert len(sims) == 8
    bs = {spec["particle"][p]["b"] for p in spec["particle"]}
    assert bs == {0.6, 1.6}  # b set by material
    for name, sim in sims.items():
        t = sim.truth
        entry = next(e for e in spec["dataset"] if e["name"] == name)
        assert t["S0"] == pytest.approx(entry["wall_ratio"] * t["mu_s"] * t["P"])
        mu_w = ph.shear_stress(t["R_i"], R_i=t["R_i"], S0=t["S0"], tau0=t["tau0"], r0=t["r0"])
        T = ph.microscopic_time(t["d"], t["rho"], t["P"])
        g_loc = ph.local_fluidity(mu_w / t["P"], mu_s=t["mu_s"], b=t["b"], T=T)
        assert t["g_i"] == pytest.approx(float(g_loc), rel=1e-12)
        # mu > mu_s over one to a few grains at the inner wall
        r = np.linspace(t["R_i"], t["R_o"], 4001)
        mu = ph.shear_stress(r, R_i=t["R_i"], S0=t["S0"], tau0=t["tau0"], r0=t["r0"]) / t["P"]
        width = (r[mu > t["mu_s"]].max() - t["R_i"]) / t["d"]
        assert 1.0 <= width <= 4.0, (name, width)
        sim.write(tmp_path / name)
        load_dataset(tmp_path / name)  # valid


def test_the_mixed_design_has_a_creeping_and_a_flowing_wall_per_type(tmp_path):
    from bayes_rheo.forward import physics as ph
    from bayes_rheo.io.datasets import load_dataset

    spec = simulate.load_scenario(BUNDLED_DATA / "mixed.toml")
    for name, sim in simulate.simulate_all(spec).items():
        t, entry = sim.truth, next(e for e in spec["dataset"] if e["name"] == name)
        U = entry.get("wall_speed", spec["cell"]["wall_speed"])
        assert sim.meta["cell"]["wall_speed"] == U
        mu_w = ph.shear_stress(t["R_i"], R_i=t["R_i"], S0=t["S0"], tau0=t["tau0"], r0=t["r0"])
        T = ph.microscopic_time(t["d"], t["rho"], t["P"])
        g_loc = float(ph.local_fluidity(mu_w / t["P"], mu_s=t["mu_s"], b=t["b"], T=T))
        if "wall_ratio" in entry:  # fast: the wall at its local fluidity
            assert t["g_i"] == pytest.approx(g_loc, rel=1e-12)
        else:  # slow: rate controlled, the wall held far below its local fluidity
            assert t["g_i"] == pytest.approx(0.05 * U / t["d"])
            assert g_loc > 100 * t["g_i"]
        sim.write(tmp_path / name)
        load_dataset(tmp_path / name)  # valid


def test_a_transitional_wall_sits_at_its_fraction_of_the_local_fluidity(tmp_path):
    from bayes_rheo.errors import OptionError
    from bayes_rheo.io.datasets import load_datasets
    from bayes_rheo.io.spec import DEFAULT_MODEL, load_spec
    from bayes_rheo.problem.observation import inner_wall_regimes

    spec = simulate.load_scenario(BUNDLED_DATA / "transitional.toml")
    sims = simulate.simulate_all(spec)
    for entry in spec["dataset"]:
        t = sims[entry["name"]].truth
        if "wall_ratio" not in entry:
            continue
        mu_w = ph.shear_stress(t["R_i"], R_i=t["R_i"], S0=t["S0"], tau0=t["tau0"], r0=t["r0"])
        T = ph.microscopic_time(t["d"], t["rho"], t["P"])
        g_loc = float(ph.local_fluidity(mu_w / t["P"], mu_s=t["mu_s"], b=t["b"], T=T))
        assert mu_w / t["P"] > t["mu_s"]  # past yield ...
        assert t["g_i"] == pytest.approx(entry["wall_local_fraction"] * g_loc, rel=1e-12)
    for name, sim in sims.items():
        sim.write(tmp_path / name)
    # ... and the default's rule calls both such walls local, with b several times the truth
    regimes = inner_wall_regimes(
        load_datasets(sorted(tmp_path.iterdir())), load_spec(DEFAULT_MODEL)
    )
    fast = [w for w in regimes if "transit" in w.dataset]
    assert [w.regime for w in fast] == ["local", "local"]
    assert all(w.b_needed > 3 * spec["particle"]["glass-disk"]["b"] for w in fast)
    bad = dict(spec["dataset"][1], wall_local_fraction=1.5)
    particle = spec["particle"]["glass-disk"]
    with pytest.raises(OptionError, match=r"glass-transit-4kPa: wall_local_fraction = 1.5"):
        simulate.simulate_dataset(bad["name"], bad, particle, spec["cell"], spec["common"],
                                  np.random.default_rng(0))  # fmt: skip


def test_a_bad_wall_fraction_names_the_scenario_file_and_writes_nothing(tmp_path, capsys):
    text = (BUNDLED_DATA / "transitional.toml").read_text()
    spec = tmp_path / "bad.toml"
    spec.write_text(text.replace("wall_local_fraction = 0.2 ", 'wall_local_fraction = "x" '))
    out = tmp_path / "out"
    assert main(["simulate", "--spec", str(spec), "--out", str(out), "--no-figure"]) == 1
    err = capsys.readouterr().err
    assert f"{spec}: dataset glass-transit-4kPa: wall_local_fraction: " in err
    assert "valid number, got 'x'" in err and "Traceback" not in err
    assert err.count(str(spec)) == 1
    assert not out.exists()


def test_a_scenario_with_missing_unknown_or_dangling_keys_names_each(tmp_path, capsys):
    text = (BUNDLED_DATA / "transitional.toml").read_text()
    text = text.replace("tau_o_rel_se = 0.10", "tau_o_rel_sd = 0.10")  # a misspelt key
    text = text.replace("wall_local_fraction = 0.12", "wall_local_fraction = 1.5")
    text = text.replace('name = "glass-creep-4kPa"\nparticle = "glass-disk"',
                        'name = "glass-creep-4kPa"\nparticle = "glass-dsk"')  # fmt: skip
    spec = tmp_path / "bad.toml"
    spec.write_text(text)
    out = tmp_path / "out"
    assert main(["simulate", "--spec", str(spec), "--out", str(out), "--no-figure"]) == 1
    err = capsys.readouterr().err
    assert f"{spec}: " in err and "Traceback" not in err and not out.exists()
    assert "common.tau_o_rel_se: field required" in err
    assert "common.tau_o_rel_sd: extra inputs are not permitted" in err
    assert "dataset glass-transit-8kPa: wall_local_fraction: input should be less than or " \
        "equal to 1, got 1.5" in err  # fmt: skip
    assert "dataset glass-creep-4kPa: particle = 'glass-dsk' has no [particle.glass-dsk]" in err
    spec.write_text("seed = [")
    assert main(["simulate", "--spec", str(spec), "--out", str(out), "--no-figure"]) == 1
    assert f"{spec}: not a TOML file" in capsys.readouterr().err


def test_a_gradient_scenario_flows_by_the_gradient_model_and_differs_from_the_cooperative(
    tmp_path,
):
    from bayes_rheo.forward.gradient import solve_gradient_flow
    from bayes_rheo.io.datasets import load_dataset

    spec = simulate.load_scenario(BUNDLED_DATA / "gradient.toml")
    sims = simulate.simulate_all(spec)
    for name, sim in sims.items():
        t = sim.truth
        assert t["rheology"] == "gradient" and "gradient model" in sim.meta["provenance"]["note"]
        stress = dict(R_i=t["R_i"], tau0=t["tau0"], r0=t["r0"], S0=t["S0"])
        T = ph.microscopic_time(t["d"], t["rho"], t["P"])
        walls = {
            f"I_{s}": float(ph.shear_stress(r, **stress)) / t["P"] * t[f"g_{s}"] * T
            for s, r in (("i", t["R_i"]), ("o", t["R_o"]))
        }
        flow = {k: t[k] for k in ("R_o", "d", "rho", "P", "mu_s", "A", "b")}
        sol = solve_gradient_flow(**flow, **stress, **walls)
        sim.write(tmp_path / name)
        ds = load_dataset(tmp_path / name)  # valid
        resolved = ds.v > 10 * t["v_floor"]
        assert resolved.sum() >= 5
        z = np.log(ds.v[resolved] / sol.speed_at(ds.r[resolved])) / (ds.v_se / ds.v)[resolved]
        assert np.median(np.abs(z)) < 1.5, name  # the data are the gradient model's flow
        # and not the cooperative model's with the same parameters
        coop = ph.speed_profile(ds.r[resolved], **flow, **stress, g_i=t["g_i"], g_o=t["g_o"])
        assert np.max(np.abs(np.log(coop / sol.speed_at(ds.r[resolved])))) > 0.1, name


def test_a_local_scenario_flows_by_the_local_law_and_stops_where_mu_falls_below_yield():
    spec = simulate.load_scenario(BUNDLED_DATA / "flowing.toml")
    for particle in spec["particle"].values():
        particle["rheology"] = "local"
    name, sim = next(iter(simulate.simulate_all(spec).items()))
    t = sim.truth
    assert t["rheology"] == "local" and "local rheology" in sim.meta["provenance"]["note"]
    grid_r = np.linspace(t["R_i"], t["R_o"], 400)
    mu = ph.shear_stress(grid_r, R_i=t["R_i"], S0=t["S0"], tau0=t["tau0"], r0=t["r0"]) / t["P"]
    params = {k: t[k] for k in ("R_i", "R_o", "d", "rho", "P", "S0", "tau0", "r0", "mu_s", "b")}
    sol = ph.solve_flow(**params, A=t["A"], rheology="local")
    yielded = sol.mu > t["mu_s"]
    assert yielded[0] and not yielded[-1], name  # a yielded layer at the inner wall, no more
    assert np.all(sol.gammadot[~yielded] == 0.0) and np.all(sol.gammadot[yielded] > 0)
    assert np.any(mu > t["mu_s"])
