"""Result files: the attrs schema, load's checks, the stored datasets."""

import json

import numpy as np
import pytest
import xarray as xr

from bayes_rheo import __version__
from bayes_rheo.errors import ResultError
from bayes_rheo.io.results import (
    ResultAttrs,
    data_hash,
    datasets_group,
    is_fit_of,
    load,
    save,
    stored_datasets,
    stored_metas,
)
from bayes_rheo.io.spec import load_spec


def a_result(datasets, spec, version=__version__, legacy=False):
    """A result as fit writes it (legacy: the datasets as a JSON attr, as before)."""
    post = xr.Dataset({"mu_s": (("chain", "draw"), np.ones((1, 3)))})
    dt = xr.DataTree.from_dict({"posterior": post})
    files = {
        ds.name: {f: (ds.path / f).read_text() for f in ("meta.toml", "profiles.csv")}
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
    back = stored_datasets(dt, tmp_path / "data")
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
