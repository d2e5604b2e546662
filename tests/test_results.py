"""Result files: the attrs schema, load's checks, the stored datasets."""

import json

import numpy as np
import pytest
import xarray as xr

from bayes_rheo import __version__
from bayes_rheo.errors import ResultError
from bayes_rheo.io.datasets import load_datasets
from bayes_rheo.io.results import (
    ResultAttrs,
    data_hash,
    datasets_group,
    is_fit_of,
    load,
    load_result,
    save,
    stored_datasets,
    stored_metas,
)
from bayes_rheo.io.spec import load_spec, parse_spec


def a_result(datasets, spec, version=__version__, legacy=False):
    """A result as fit writes it (legacy: the datasets as a JSON attr, as before)."""
    post = xr.Dataset({"mu_s": (("chain", "draw"), np.ones((1, 3)))})
    dt = xr.DataTree.from_dict({"posterior": post})
    files = {
        ds.name: {f: ds.files[f].decode() for f in ("meta.toml", "profiles.csv")}
        for ds in datasets
    }
    attrs = ResultAttrs(
        bayes_rheo_version=version,
        model_spec=spec.model_dump_json(),
        model_name=spec.name,
        data_hash=data_hash(datasets),
        datasets=json.dumps(files) if legacy else None,
        seed=0,
        wall_time_s=1.0,
    )
    if not legacy:
        dt["datasets"] = xr.DataTree(datasets_group(datasets))
    dt.attrs.update({**attrs.model_dump(exclude_none=True), "result_id": attrs.result_id})
    return dt


@pytest.mark.parametrize("suffix", [".nc", ".zarr"])
@pytest.mark.parametrize("legacy", [False, True])
def test_a_saved_result_loads_with_its_datasets_and_identity(bundled, tmp_path, legacy, suffix):
    spec = load_spec()
    two = bundled[:2]
    path = save(a_result(two, spec, legacy=legacy), tmp_path / f"r{suffix}")
    dt = load(path)
    assert is_fit_of(dt, two, spec) and not is_fit_of(dt, bundled[:3], spec)
    assert not is_fit_of(dt, two, load_spec("pooled"))
    assert [m["dataset"] for m in stored_metas(dt).values()] == [ds.name for ds in two]
    back = stored_datasets(dt)
    assert [ds.content_hash() for ds in back] == [ds.content_hash() for ds in two]
    ids = {ResultAttrs.model_validate(dict(dt.attrs)).result_id, dt.attrs["result_id"]}
    assert len(ids) == 1 and len(ids.pop()) == 16


def test_load_names_the_bad_fields_and_warns_on_another_version(bundled, tmp_path):
    spec = load_spec()
    dt = a_result(bundled[:1], spec)
    del dt.attrs["model_spec"]
    dt.attrs["data_hash"] = "not a hash"
    path = save(dt, tmp_path / "bad.nc")
    with pytest.raises(ResultError, match=r"bad\.nc: not a result.*model_spec.*data_hash"):
        load(path)
    assert load(path, check=False).attrs["data_hash"] == "not a hash"
    old = save(a_result(bundled[:1], spec, version="0.0.1"), tmp_path / "old.nc")
    with pytest.warns(UserWarning, match="written by bayes_rheo 0.0.1"):
        load(old)


def test_the_stored_data_are_the_bytes_fitted(bundled, tmp_path):
    # a CRLF meta.toml validates; read back as text it would lose its CRs, and a file
    # edited after loading would be stored unlike the data fitted
    folder = tmp_path / bundled[0].name
    folder.mkdir()
    meta = (bundled[0].path / "meta.toml").read_bytes().replace(b"\n", b"\r\n")
    (folder / "meta.toml").write_bytes(meta)
    (folder / "profiles.csv").write_bytes((bundled[0].path / "profiles.csv").read_bytes())
    ds = load_datasets([folder])
    (folder / "profiles.csv").write_text("edited after loading\n")
    path = save(a_result(ds, load_spec()), tmp_path / "r.nc")
    result = load_result(path)  # load checks the stored files against data_hash
    (back,) = result.datasets
    assert back.files == ds[0].files and back.content_hash() == ds[0].content_hash()
    assert result.attrs.data_hash == data_hash(ds)
    assert str(back.path) == str(path / ds[0].name)


def test_a_stored_dataset_unlike_the_data_hash_is_refused(bundled, tmp_path):
    dt = a_result(bundled[:2], load_spec())
    text = dt["datasets"]["profiles_csv"].values.copy()
    text[1] = text[1].replace("\n", "\r\n")
    dt["datasets"] = xr.DataTree(
        dt["datasets"].to_dataset().assign(profiles_csv=("dataset", text))
    )
    path = save(dt, tmp_path / "r.nc")
    with pytest.raises(ResultError, match=r"r\.nc: datasets: .* not the data that were fitted"):
        load(path)


def test_the_result_id_is_of_the_spec_values_not_its_text(bundled, tmp_path):
    spec = load_spec()
    commented = parse_spec("# a comment\n" + spec.source.split("\n# ---- base")[0], "c.toml")
    assert commented.source != spec.source
    a, b = a_result(bundled[:2], spec), a_result(bundled[:2], commented)
    assert a.attrs["result_id"] == b.attrs["result_id"]
    assert is_fit_of(b, bundled[:2], spec) and is_fit_of(a, bundled[:2], commented)
    other = spec.model_copy(
        update={
            "solver": spec.solver.model_copy(
                update={"cells_per_grain": 2 * spec.solver.cells_per_grain}
            )
        }
    )
    assert a_result(bundled[:2], other).attrs["result_id"] != a.attrs["result_id"]
    assert not is_fit_of(a, bundled[:2], other)


def test_load_checks_the_result_id(bundled, tmp_path):
    dt = a_result(bundled[:1], load_spec())
    dt.attrs["seed"] = 5  # not part of the identity: still loads
    load(save(dt, tmp_path / "seed.nc"))
    dt.attrs["data_hash"] = "0" * 64
    path = save(dt, tmp_path / "r.nc")
    with pytest.raises(ResultError, match=r"r\.nc: result_id: \w+ is not the id of the stored"):
        load(path)
    assert load(path, check=False).attrs["data_hash"] == "0" * 64
