"""The fused likelihood kernel against the reference forward model (numpy and PyTensor)."""

import numpy as np
import pytensor
import pytensor.tensor as pt
import pytest
from reference import AS_WRITTEN
from reference.graph import flow_graph
from scipy.optimize import brentq, minimize_scalar

from bayes_rheo.forward import kernel as K
from bayes_rheo.forward import physics as ph
from bayes_rheo.forward.grid import Grid
from bayes_rheo.inference.ops import log_speed_batch_op

CELL = dict(R_i=0.10, R_o=0.27, d=0.0085, rho=1140.0)
RINGS = CELL["R_i"] + CELL["d"] * (0.25 + 0.5 * np.arange(40))
# creeping: the wall stress ratio 2% above mu_s, the flow localised at the wall
CREEPING = {
    **dict(P=10000.0, S0=2450.0, tau0=600.0, r0=0.03, mu_s=0.24, A=0.28, b=1.1),
    **dict(g_i=0.05, g_o=1e-6, nu=0.5),
}
# flowing: mu > mu_s over several grains, a short cooperative length
FLOWING = dict(CREEPING, S0=3300.0, tau0=300.0, A=0.15, b=0.6, g_i=2.0, g_o=1e-3)
MODES = [
    ("dirichlet", "dirichlet", "cooperative"),
    ("zero_flux", "dirichlet", "cooperative"),
    ("dirichlet", "zero_flux", "cooperative"),
    ("zero_flux", "zero_flux", "cooperative"),
    ("dirichlet", "dirichlet", "local"),
    # the cooperative length's exponent free: nu about 0.35 and 0.75 (see _sweep)
    ("dirichlet", "dirichlet", "free"),
    ("zero_flux", "dirichlet", "free"),
    ("dirichlet", "zero_flux", "free"),
]


def _kind(rheology: str) -> dict:
    """``rheology`` and ``exponent`` of a mode (``"free"``: cooperative, exponent free)."""
    if rheology == "free":
        return {"rheology": "cooperative", "exponent": "free"}
    return {"rheology": rheology}


def _params(case: dict) -> np.ndarray:
    return np.array([case[name] for name in K.PARAMS])


def _sweep(seed: int, count: int) -> list[np.ndarray]:
    """Parameter sets about both regimes, each parameter moved by up to ~30%.

    The exponent ``nu`` is about 0.35 in the creeping sets and about 0.75 in the
    flowing ones (a fixed-exponent layout does not read it).
    """
    rng = np.random.default_rng(seed)
    out = []
    for base in (dict(CREEPING, nu=0.35), dict(FLOWING, nu=0.75)):
        for _ in range(count):
            out.append(_params(base) * np.exp(rng.uniform(-0.3, 0.3, K.NPAR)))
    return out


def _run(params, *, n, inner, outer, rheology, rings=RINGS, cell=CELL):
    layout = K.layout(**cell, n=n, inner=inner, outer=outer, **_kind(rheology))[None]
    offsets = np.array([0, rings.size])
    return K.log_speed_batch(np.atleast_2d(params), layout, offsets, rings)


def _reference_jacobian(n, inner, outer, rheology, cell=CELL, rings=RINGS):
    """Compiled log v and its Jacobian from the PyTensor reference graph."""
    grid = Grid.make(cell["R_i"], cell["R_o"], n)
    theta = pt.dvector("theta")
    fg = flow_graph(
        rings,
        grid=grid,
        d=cell["d"],
        rho=cell["rho"],
        **{name: theta[i] for i, name in enumerate(K.PARAMS)},
        inner=inner,
        outer=outer,
        **_kind(rheology),
    )
    jac = pytensor.gradient.jacobian(fg.log_v_at, theta, vectorize=True)  # no Scan: fast build
    return pytensor.function([theta], [fg.log_v_at, jac], mode=AS_WRITTEN)


# the free exponent's wall modes are checked against the numpy model and finite
# differences below; one compiled reference Jacobian of it is enough here. The local
# rheology has no field equation: its reference is the exact quadrature (below).
@pytest.mark.parametrize(
    ("inner", "outer", "rheology"),
    [m for m in MODES if m[2] == "cooperative" or m == ("dirichlet", "dirichlet", "free")],
)
def test_values_and_jacobian_equal_the_reference_graph(inner, outer, rheology):
    n = 160
    reference = _reference_jacobian(n, inner, outer, rheology)
    worst_v, worst_j = 0.0, 0.0
    for theta in _sweep(1, 3):
        ref_v, ref_j = reference(theta)
        logv, jac = _run(theta, n=n, inner=inner, outer=outer, rheology=rheology)
        assert np.all(np.isfinite(logv))
        worst_v = max(worst_v, np.max(np.abs(logv - ref_v) / np.abs(ref_v)))
        # per ring, relative to the largest sensitivity of that ring
        scale = np.max(np.abs(ref_j), axis=1, keepdims=True) + 1e-300
        worst_j = max(worst_j, np.max(np.abs(jac - ref_j) / scale))
    assert worst_v < 1e-12
    assert worst_j < 1e-10


@pytest.mark.parametrize(("inner", "outer", "rheology"), MODES)
def test_values_equal_the_numpy_forward_model(inner, outer, rheology):
    grid = Grid.make(CELL["R_i"], CELL["R_o"], 200)
    for theta in _sweep(2, 2):
        kw = dict(zip(K.PARAMS, theta, strict=True))
        if rheology == "local":  # the exact quadrature, whatever the grid
            kw.pop("nu")
            ref = ph.solve_flow(**CELL, **kw, grid=grid, rheology="local").speed_at(RINGS)
        else:
            if rheology != "free":
                kw["nu"] = 0.5  # the fixed exponent
            ref = ph.speed_profile(RINGS, **CELL, **kw, inner=inner, outer=outer, grid=grid)
        logv, _ = _run(theta, n=200, inner=inner, outer=outer, rheology=rheology)
        np.testing.assert_allclose(logv, np.log(np.maximum(ref, 1e-300)), rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize(("inner", "outer", "rheology"), MODES)
def test_jacobian_against_finite_differences(inner, outer, rheology):
    theta = _params(FLOWING if inner == "zero_flux" else CREEPING)
    if rheology == "free":
        theta[K.PARAMS.index("nu")] = 0.4 if inner == "zero_flux" else 0.65
    _, jac = _run(theta, n=160, inner=inner, outer=outer, rheology=rheology)
    for j in range(K.NPAR):
        step = 1e-6 * theta[j]
        up, down = theta.copy(), theta.copy()
        up[j] += step
        down[j] -= step
        fd = (
            _run(up, n=160, inner=inner, outer=outer, rheology=rheology)[0]
            - _run(down, n=160, inner=inner, outer=outer, rheology=rheology)[0]
        ) / (2 * step)
        # d log v / d log theta_j, to the accuracy of a central difference
        np.testing.assert_allclose(jac[:, j] * theta[j], fd * theta[j], rtol=1e-5, atol=1e-6)


def test_a_batch_of_different_grids_equals_one_call_per_dataset():
    cells = [
        (dict(CELL), 160, _params(CREEPING)),
        (dict(CELL, d=0.0056, rho=1150.0), 243, _params(FLOWING)),
        (dict(R_i=0.05, R_o=0.2, d=0.01, rho=1060.0), 120, _params(CREEPING) * 0.9),
    ]
    layouts, params, rings, alone = [], [], [], []
    for cell, n, theta in cells:
        r = cell["R_i"] + cell["d"] * (
            0.25 + 0.5 * np.arange(int((cell["R_o"] - cell["R_i"]) / cell["d"] * 2) - 1)
        )
        layouts.append(K.layout(**cell, n=n))
        params.append(theta)
        rings.append(r)
        alone.append(
            _run(
                theta,
                n=n,
                inner="dirichlet",
                outer="dirichlet",
                rheology="cooperative",
                rings=r,
                cell=cell,
            )
        )
    for order in ([0, 1, 2], [2, 0, 1], [1, 2, 0]):
        offsets = np.concatenate([[0], np.cumsum([rings[k].size for k in order])])
        logv, jac = K.log_speed_batch(
            np.array([params[k] for k in order]),
            np.array([layouts[k] for k in order]),
            offsets,
            np.concatenate([rings[k] for k in order]),
        )
        for pos, k in enumerate(order):
            part = slice(offsets[pos], offsets[pos + 1])
            np.testing.assert_array_equal(logv[part], alone[k][0])
            np.testing.assert_array_equal(jac[part], alone[k][1])


def test_a_failed_solve_is_nan_for_its_own_dataset_only():
    rings = np.concatenate([RINGS, RINGS])
    layout = np.array([K.layout(**CELL, n=160)] * 2)
    bad = _params(CREEPING)
    bad[K.PARAMS.index("A")] = np.nan
    logv, jac = K.log_speed_batch(
        np.array([bad, _params(CREEPING)]), layout, np.array([0, 40, 80]), rings
    )
    assert np.all(np.isnan(logv[:40])) and np.all(np.isnan(jac[:40]))
    assert np.all(np.isfinite(logv[40:])) and np.all(np.isfinite(jac[40:]))
    negative = _params(CREEPING)
    negative[K.PARAMS.index("P")] = -1.0
    assert np.all(
        np.isnan(
            _run(negative, n=160, inner="dirichlet", outer="dirichlet", rheology="cooperative")[0]
        )
    )


def test_the_scheme_constants_have_one_home_shared_with_the_reference():
    # the reference solve uses the kernel's own objects, not copies kept equal by hand
    from bayes_rheo.forward import grid, numerov, speed

    used = [(grid, "Z_SERIES"), (numerov, "Z_MAX"), (numerov, "Z_SERIES"), (speed, "WALL_CELLS")]
    for module, name in used:
        assert getattr(module, name) is getattr(K, name), (module.__name__, name)
    np.testing.assert_array_equal([K.GAUSS_T0, K.GAUSS_T1], numerov._GAUSS_T)


def test_layout_rejects_unknown_modes_and_bad_cells():
    with pytest.raises(ValueError, match="inner"):
        K.layout(**CELL, n=100, inner="slip")
    with pytest.raises(ValueError, match="rheology"):
        K.layout(**CELL, n=100, rheology="viscous")
    with pytest.raises(ValueError, match="R_i < R_o"):
        K.layout(R_i=0.3, R_o=0.2, d=0.01, rho=1000.0, n=100)


def test_op_gradient_is_the_jacobian_contracted_per_dataset():
    rings = np.concatenate([RINGS, RINGS[:30]])
    layout = np.array([K.layout(**CELL, n=160), K.layout(**CELL, n=120)])
    offsets = np.array([0, 40, 70])
    theta = np.array([_params(CREEPING), _params(FLOWING)])
    weights = np.random.default_rng(3).normal(size=rings.size)
    P = pt.dmatrix("P")
    logv, _ = log_speed_batch_op(P, layout, offsets, rings)
    cost = pt.dot(weights, logv)
    for mode in ("NUMBA", "FAST_COMPILE"):
        f = pytensor.function([P], [logv, pytensor.grad(cost, P)], mode=mode)
        value, grad = f(theta)
        ref_v, ref_j = K.log_speed_batch(theta, layout, offsets, rings)
        np.testing.assert_array_equal(value, ref_v)
        expected = np.stack([weights[:40] @ ref_j[:40], weights[40:] @ ref_j[40:]])
        np.testing.assert_allclose(grad, expected, rtol=1e-13)


def test_the_ops_outputs_are_typed_from_the_kernels_parameters():
    layout = np.array([K.layout(**CELL, n=120, exponent="free")])
    offsets = np.array([0, RINGS.size])
    node = log_speed_batch_op.make_node(pt.dmatrix("P"), layout, offsets, RINGS)
    assert node.outputs[1].type.shape == (RINGS.size, K.NPAR)
    shapes = log_speed_batch_op.infer_shape(node, [(1, K.NPAR), layout.shape, (2,), (40,)])
    assert shapes == [(RINGS.size,), (RINGS.size, K.NPAR)]
    logv, jac = K.log_speed_batch(_params(dict(FLOWING, nu=0.4))[None], layout, offsets, RINGS)
    for out, value in zip(node.outputs, (logv, jac), strict=True):
        out.type.filter(value, strict=True)  # the kernel's arrays fit the declared types


def test_the_op_passes_verify_grad_with_the_exponent_free():
    # in log parameters, so that every column (nu's included) moves by the same relative
    # step; the nu column is non-zero only in a free-exponent layout
    layout = np.array([K.layout(**CELL, n=120, exponent="free")] * 2)
    offsets = np.array([0, 40, 70])
    rings = np.concatenate([RINGS, RINGS[:30]])
    log_theta = np.log([_params(dict(CREEPING, nu=0.4)), _params(dict(FLOWING, nu=0.6))])
    weights = np.random.default_rng(5).normal(size=rings.size)
    _, jac = K.log_speed_batch(np.exp(log_theta), layout, offsets, rings)
    assert np.abs(jac[:, K.PARAMS.index("nu")]).max() > 1e-2

    def cost(log_p):
        return pt.dot(weights, log_speed_batch_op(pt.exp(log_p), layout, offsets, rings)[0])

    pytensor.gradient.verify_grad(
        cost, [log_theta], rng=np.random.default_rng(0), eps=1e-7, abs_tol=1e-4, rel_tol=1e-5,
        mode="FAST_COMPILE",
    )  # fmt: skip


@pytest.mark.filterwarnings("error")
def test_zero_stress_at_the_inner_wall_is_finite_and_equals_the_reference():
    # S0 = 0, basal friction only: mu(R_i) = 0 exactly, yielded further out
    case = dict(FLOWING, S0=0.0, tau0=3.0e3, r0=0.01)
    theta = _params(case)
    logv, jac = _run(theta, n=160, inner="dirichlet", outer="dirichlet", rheology="cooperative")
    assert np.all(np.isfinite(logv)) and np.all(np.isfinite(jac))
    ref_v, ref_j = _reference_jacobian(160, "dirichlet", "dirichlet", "cooperative")(theta)
    np.testing.assert_allclose(logv, ref_v, rtol=1e-12)
    scale = np.max(np.abs(ref_j), axis=1, keepdims=True)
    assert np.max(np.abs(jac - ref_j) / scale) < 1e-10


def test_the_kernels_compiled_code_is_cached_by_content_outside_the_source_tree(tmp_path):
    """A fresh clone finds the kernel a clone at another path compiled (same source)."""
    import inspect
    import shutil

    from bayes_rheo.forward import _cache

    entry = K.log_speed_batch
    locator = entry._cache._impl.locator
    assert isinstance(locator, _cache.KernelCacheLocator)
    assert locator.get_cache_path() == _cache.cache_root()
    assert "__pycache__" not in locator.get_cache_path()
    # the same source elsewhere: the same cache directory, file names and stamp
    copy = tmp_path / "clone" / "kernel.py"
    copy.parent.mkdir()
    shutil.copy(inspect.getfile(entry.py_func), copy)
    elsewhere = _cache.KernelCacheLocator(entry.py_func, str(copy))
    assert elsewhere.get_cache_path() == locator.get_cache_path()
    assert elsewhere.get_disambiguator() == locator.get_disambiguator()
    assert elsewhere.get_source_stamp() == locator.get_source_stamp()
    copy.write_text(copy.read_text() + "\n# edited\n")
    assert _cache.KernelCacheLocator(entry.py_func, str(copy)).get_source_stamp() != (
        locator.get_source_stamp()
    )
    # functions of other modules keep numba's own locators
    assert _cache.KernelCacheLocator.from_function(ph.microscopic_time, ph.__file__) is None


LOCAL_CELL = dict(R_i=0.08, R_o=0.20, d=0.006, rho=1150.0)


@pytest.mark.parametrize("per_grain", [8, 16])
def test_local_speeds_are_exact_at_a_ring_just_short_of_the_flow_front(per_grain):
    # the front a fraction of a cell beyond a ring, where v goes to zero as the square of
    # the distance: nodes and interpolation missed it (a ring 0.3 of a 16-a-grain cell
    # short of the front came out 2.4 times too fast at 16 a grain, 6.4 times at the
    # spec's 8)
    cell = LOCAL_CELL
    n = Grid.default(cell["R_i"], cell["R_o"], cell["d"], per_grain).n
    h = (cell["R_o"] - cell["R_i"]) / n
    run = dict(n=n, inner="dirichlet", outer="dirichlet", rheology="local", cell=cell)
    for tau0 in (0.0, 300.0):
        kw = dict(P=5000.0, S0=1620.0, tau0=tau0, r0=0.02, mu_s=0.24, A=0.0, b=1.6)
        kw |= dict(g_i=0.0, g_o=0.0)
        stress = dict(R_i=cell["R_i"], S0=kw["S0"], tau0=tau0, r0=kw["r0"])
        front = brentq(
            lambda x: ph.shear_stress(x, **stress) / kw["P"] - kw["mu_s"],  # noqa: B023
            cell["R_i"], cell["R_o"], xtol=1e-16,
        )  # fmt: skip
        short = front - h * np.array([0.3, 1e-3, 1e-6])
        rings = np.sort(np.r_[cell["R_i"] + cell["d"] * (0.25 + 0.5 * np.arange(6)), short])
        rings = np.append(rings, front + 0.1 * h)
        theta = _params(dict(kw, nu=0.5))
        logv, jac = _run(theta, rings=rings, **run)
        ref = ph.solve_flow(**cell, **kw, rheology="local").speed_at(rings)
        moving = ref > 0.0
        assert np.array_equal(moving, rings < front)
        # to rounding: near the front mu - mu_s ~ 2 mu_s (front - r) / front, rounded at
        # 1e-16 of mu
        rounding = 1e-16 * front / (front - rings[moving])
        assert np.all(np.abs(logv[moving] - np.log(ref[moving])) < 1e-11 + 1e3 * rounding)
        assert np.all(logv[~moving] == np.log(K._TINY))
        # the Jacobian at the ring 0.3 of a cell short of the front
        ring = short[:1]
        for j in np.nonzero(theta)[0]:
            step = 1e-7 * theta[j]
            up, down = theta.copy(), theta.copy()
            up[j] += step
            down[j] -= step
            fd = (_run(up, rings=ring, **run)[0][0] - _run(down, rings=ring, **run)[0][0]) / (
                2 * step
            )
            i = int(np.searchsorted(rings, ring[0]))
            assert jac[i, j] * theta[j] == pytest.approx(fd * theta[j], rel=1e-5, abs=1e-6)


@pytest.mark.parametrize(("band", "per_grain"), [("three cells", 8), ("one node", 16)])
def test_local_speeds_where_the_stress_ratio_peaks_inside_the_cell(band, per_grain):
    # basal friction lifting mu past the geometric decay (tau0 / r0 > 2 S0 / R_i): mu
    # peaks away from the walls, yielded over a band about the peak, three cells wide or
    # just holding the node nearest the peak (there Newton from the chord left the sign
    # bracket, and the rings inward came out 6-17 times too slow)
    cell = LOCAL_CELL
    kw = dict(P=5000.0, S0=1000.0, tau0=2000.0, r0=0.005, A=0.0, b=1.6, g_i=0.0, g_o=0.0)
    stress = dict(R_i=cell["R_i"], S0=kw["S0"], tau0=kw["tau0"], r0=kw["r0"])

    def mu(x):
        return ph.shear_stress(x, **stress) / kw["P"]

    peak = minimize_scalar(lambda x: -mu(x), bounds=(cell["R_i"], cell["R_o"]), method="bounded",
                           options={"xatol": 1e-12}).x  # fmt: skip
    n = Grid.default(cell["R_i"], cell["R_o"], cell["d"], per_grain).n
    h = (cell["R_o"] - cell["R_i"]) / n
    if band == "three cells":
        curvature = -(mu(peak + 1e-5) + mu(peak - 1e-5) - 2 * mu(peak)) / 1e-10  # -mu''
        kw["mu_s"] = mu(peak) - 0.5 * curvature * (1.5 * h) ** 2
    else:
        node = cell["R_i"] + h * round((peak - cell["R_i"]) / h)
        kw["mu_s"] = mu(node) - 1e-9
        assert mu(node - h) < kw["mu_s"] and mu(node + h) < kw["mu_s"]
    rings = np.r_[cell["R_i"] + cell["d"] * (0.25 + 0.5 * np.arange(4)), peak]
    theta = _params(dict(kw, nu=0.5))
    logv, _ = _run(theta, n=n, inner="dirichlet", outer="dirichlet", rheology="local",
                   rings=rings, cell=cell)  # fmt: skip
    ref = ph.solve_flow(**cell, **kw, rheology="local").speed_at(rings)
    assert np.all(ref > 0)  # the inner rings turn with the band
    np.testing.assert_allclose(logv, np.log(ref), atol=1e-9)
