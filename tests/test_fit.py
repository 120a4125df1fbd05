"""Fitting (jaxleaf._fit, jaxleaf._fit_cli): gradients vs finite differences, recovery of known
rates, padding, growth-history replay, data matching, one-line errors, the notebook.

float64 throughout. Compiles are shared through module-scoped problems of equal shapes.
"""

import os
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxleaf  # noqa: F401  (float64)
from jaxleaf import MechParams, Simulation, TopologyOptions, grid, hex_tissue, pack
from jaxleaf._chemistry import Chemistry
from jaxleaf._fit import (
    FitError,
    _device_targets,
    _starts,
    _value_and_grad,
    build_targets,
    centroids,
    fit,
    fit_batch,
    get_values,
    read_data,
    record_history,
    replay,
    setup,
    synthetic_columns,
    write_data_csv,
)
from jaxleaf._fit_cli import main as fit_main
from jaxleaf._growth import ConstantGrowth
from jaxleaf.models import AuxinGrowth, Morphogen

REPO = Path(__file__).resolve().parents[1]
TIMES = [10.0, 30.0, 80.0]


def _grad_vs_fd(problem, targets, u, h=1e-5):
    """Analytic gradient of the fit loss in the transformed space and central differences."""
    dev = _device_targets(targets)
    u = jnp.asarray(u)
    _, g = _value_and_grad(u, dev, problem)

    def f(uu):  # the same compiled program as the gradient (one compile per test)
        return float(_value_and_grad(uu, dev, problem)[0])

    fd = []
    for i in range(u.shape[0]):
        e = jnp.zeros_like(u).at[i].set(h)
        fd.append((f(u + e) - f(u - e)) / (2 * h))
    return np.asarray(g), np.asarray(fd)


# ---------------------------------------------------------------------- Fig. 3 morphogen
@pytest.fixture(scope="module")
def morph():
    t = hex_tissue(4, 4, radius=10.0)
    truth = Morphogen(D=(2.0,), aux_breakdown=0.05, leaf_tip_source=1.0)
    truth.initial_conditions(t)
    clean = synthetic_columns(truth, t, TIMES)
    noisy = synthetic_columns(truth, t, TIMES, noise=0.03, seed=5)
    start = Morphogen(D=(0.4,), aux_breakdown=0.25, leaf_tip_source=1.0)  # factor 5 off
    return t, truth, start, clean, noisy


def test_morphogen_gradient_matches_central_differences(morph):
    """Fig. 3: d loss / d (log D, log decay, log source) against central differences, on a
    state with 4x padded capacity (padded cells and walls present: gradients finite)."""
    t, truth, start, clean, _ = morph
    cap = pack(t).capacity
    problem, tg = setup(start, t, clean, ["D", "aux_breakdown", "leaf_tip_source"],
                        rtol=1e-10, atol=1e-12, capacity=cap._replace(C=4 * cap.C, W=4 * cap.W))
    assert tg.obs.shape[1] == 4 * cap.C and not tg.mask[:, t.n_cells:].any()
    u = _starts(problem.specs, get_values(problem.model, problem.specs))
    g, fd = _grad_vs_fd(problem, tg, u)
    assert np.all(np.isfinite(g))
    assert np.all(np.abs(g) > 1e-6), g  # a real gradient at the start, not a flat spot
    np.testing.assert_allclose(g, fd, rtol=1e-5)


def test_morphogen_recovery_clean_and_noisy(morph):
    """Two data sets fitted at once (vmapped): exact data recovered within 2 %, 3 % noisy data
    within 3 reported standard errors; starting a factor 5 away. The noise is relative
    (multiplicative), so the loss is on log concentrations, where it is homoscedastic as the
    Gauss-Newton error estimate assumes."""
    t, truth, start, clean, noisy = morph
    res = fit_batch(start, t, None, ["D", "aux_breakdown"], datasets=[clean, noisy],
                    learning_rate=0.1, steps=400, tol=1e-10, loss="log_mse")
    true = np.array([2.0, 0.05])
    ok, nz = res
    assert ok.start == pytest.approx([0.4, 0.25])
    np.testing.assert_allclose(ok.values, true, rtol=0.02)
    se = nz.uncertainty.stderr
    assert np.all(np.isfinite(se)) and np.all(se / true < 0.2), se
    assert np.all(np.abs(nz.values - true) < 3 * se), (nz.values, se)
    assert np.all(nz.uncertainty.identifiable)
    assert nz.uncertainty.correlation.shape == (2, 2)
    # the noisy fit's residual variance estimates the noise (3 % relative = 0.03 in log)
    assert nz.uncertainty.residual_variance == pytest.approx(0.03 ** 2, rel=0.5)


@pytest.mark.slow
def test_padded_capacity_gives_finite_equal_gradients(morph):
    t, truth, start, clean, _ = morph
    names = ["D", "aux_breakdown"]
    p1, tg1 = setup(start, t, clean, names)
    cap = pack(t, headroom=1.0).capacity  # what setup packs a fixed tissue at
    p2, tg2 = setup(start, t, clean, names, capacity=cap._replace(C=4 * cap.C, W=4 * cap.W))
    assert tg2.obs.shape[1] == 4 * tg1.obs.shape[1]
    u = jnp.asarray(_starts(p1.specs, get_values(p1.model, p1.specs)))
    v1, g1 = _value_and_grad(u, _device_targets(tg1), p1)
    v2, g2 = _value_and_grad(u, _device_targets(tg2), p2)
    assert np.all(np.isfinite(np.asarray(g2)))
    np.testing.assert_allclose(np.asarray(g2), np.asarray(g1), rtol=1e-8)
    assert float(v2) == pytest.approx(float(v1), rel=1e-10)


# ---------------------------------------------------------------------- Fig. 5 auxin / PIN
def _auxin_tissue(seed=0, n=3):
    t = hex_tissue(n, n, radius=10.0)
    AuxinGrowth().initial_conditions(t)
    rng = np.random.default_rng(seed)
    t.chem[:, 0] = rng.uniform(0.2, 1.0, t.n_cells)
    t.chem[:, 1] = 1.0
    return t


@pytest.mark.slow  # ~60 s on a loaded 2-core machine (one ~20 s compile of the PIN model's grad)
def test_auxin_growth_gradient_matches_central_differences():
    """Fig. 5: PIN transport rate and the PIN, auxin source/decay and diffusion rates."""
    t = _auxin_tissue()
    truth = AuxinGrowth(leaf_tip_source=0.01, D=(0.01, 0.0))
    data = synthetic_columns(truth, t, [20.0, 60.0], chemicals=["auxin"])
    start = AuxinGrowth(leaf_tip_source=0.02, D=(0.03, 0.0), transport_rate=1.0, k1=0.5,
                        k2=0.6, aux_breakdown=0.01)
    names = ["transport", "k1", "k2", "D[0]", "aux_breakdown", "leaf_tip_source"]
    problem, tg = setup(start, t, data, names, rtol=1e-10, atol=1e-12)
    assert problem.specs[0].field == "transport_rate"
    u = _starts(problem.specs, get_values(problem.model, problem.specs))
    g, fd = _grad_vs_fd(problem, tg, u)
    assert np.all(np.abs(g) > 1e-9), g
    np.testing.assert_allclose(g, fd, rtol=1e-5)


# ---------------------------------------------------------------------- growing tissue
@pytest.fixture(scope="module")
def growth():
    """A growth history with two rounds of divisions (4 -> 8 -> 16 cells) and no relaxation (so
    no Metropolis compile): a small base area makes every cell divide twice."""
    out = {}
    for name, model in (("morphogen", Morphogen(D=(0.5,), aux_breakdown=0.05)),
                        ("auxin", AuxinGrowth(leaf_tip_source=0.01, D=(0.01, 0.0)))):
        t = grid(2, 2, size=10.0, sub=2)
        chem = Chemistry(model, rd_dt=5.0, rtol=1e-10, atol=1e-12)
        chem.initial_conditions(t)
        if name == "auxin":
            t.chem[:, 0] = np.linspace(0.2, 1.0, t.n_cells)
            t.chem[:, 1] = 1.0
        t.base_area = 20.0
        cap = pack(t).capacity
        cap = cap._replace(N=4 * cap.N, E=4 * cap.E, C=max(cap.C, 32), W=4 * cap.W)
        sim = Simulation(t, params=MechParams(), mechanics=None, topology=TopologyOptions(),
                         housekeeping=ConstantGrowth(cell_expansion_rate=0.0), chemistry=chem,
                         capacity=cap)
        out[name] = (model, record_history(sim, 4), chem)
    return out


def test_history_has_divisions_at_one_capacity(growth):
    _, h, _ = growth["morphogen"]
    assert h.n_cells[0] == 4 and h.n_cells[-1] == 16 and len(set(h.n_cells)) == 3
    shapes = {x.shape[1:] for x in jax.tree.leaves(h.replay.states)}
    assert h.replay.states.cell_mask.shape == (4, h.capacity)
    assert len(shapes) > 1  # stacked leaves of several kinds, all sharing the leading axis 4


@pytest.mark.parametrize("name", ["morphogen", "auxin"])
def test_replay_reproduces_the_simulation(growth, name):
    """With the true rates the replay (division map as a gather, wall remap as a weighted
    gather, dilution) gives the simulation's own chemicals after every step."""
    model, h, chem = growth[name]
    pred, ok = replay(model, h, chem.cfg)
    assert bool(ok)
    pred = np.asarray(pred)
    for k, ce in enumerate(h.chem_end):
        np.testing.assert_allclose(pred[k + 1, : len(ce)], ce, rtol=1e-9, atol=1e-13)
    if name == "auxin":
        assert float(np.max(np.abs(np.asarray(h.replay.wall0)))) == 0.0
        assert np.ptp(pred[-1, :16, 1]) > 0  # PIN moved: the membranes matter in the replay


def test_growth_gradient_matches_central_differences(growth):
    """Gradients through the chemistry of a growing tissue (geometry replayed, fixed)."""
    model, h, chem = growth["morphogen"]
    truth = Morphogen(D=(0.5,), aux_breakdown=0.05)
    data = synthetic_columns(truth, h, list(h.times[1:]), cfg=chem.cfg)
    start = Morphogen(D=(1.5,), aux_breakdown=0.02)
    problem, tg = setup(start, h, data, ["D", "aux_breakdown", "leaf_tip_source"],
                        chemistry=chem)
    assert tg.mask[-1, :16].all() and not tg.mask[-1, 16:].any()
    u = _starts(problem.specs, get_values(problem.model, problem.specs))
    g, fd = _grad_vs_fd(problem, tg, u)
    assert np.all(np.isfinite(g)) and np.all(np.abs(g) > 1e-9)
    np.testing.assert_allclose(g, fd, rtol=1e-5)


# ---------------------------------------------------------------------- data
def test_data_by_position_and_missing_values(tmp_path):
    t = hex_tissue(3, 3, radius=10.0)
    Morphogen().initial_conditions(t)
    cen = centroids(t)
    rows = {"time": [1.0, 1.0, 2.0, 2.0], "x": cen[[0, 5, 5, 7], 0] + 0.5,
            "y": cen[[0, 5, 5, 7], 1] - 0.5, "chemical": ["morphogen"] * 4,
            "value": [0.1, 0.2, np.nan, 0.4]}
    p = write_data_csv({k: np.asarray(v, object if k == "chemical" else float)
                        for k, v in rows.items()}, tmp_path / "d.csv")
    cols = read_data(p)
    assert np.isnan(cols["value"][2])
    tg = build_targets(cols, ("morphogen",), np.array([1.0, 2.0]), [9, 9], 16,
                       lambda k: cen)
    assert tg.mask.sum() == 3  # the NaN row is masked out
    assert sorted(map(tuple, tg.rows.tolist())) == [(0, 0, 0), (0, 5, 0), (1, 7, 0)]
    assert tg.obs[1, 7, 0] == 0.4
    far = dict(cols, x=np.full(4, 1e4))
    with pytest.raises(FitError, match="not near any cell"):
        build_targets(far, ("morphogen",), np.array([1.0, 2.0]), [9, 9], 16, lambda k: cen)


# ---------------------------------------------------------------------- bad fit files
BAD_BASE = """
[tissue]
start = "hex"
nx = 3
ny = 3
[effects]
enabled = ["chemistry"]
[chemistry]
model = "morphogen"
[fit]
params = {params}
[data]
file = "data.csv"
"""


@pytest.mark.parametrize("params,data,key,msg", [
    ('["D", "diffusion_speed"]', "time,cell,chemical,value\n1,0,morphogen,0.1\n",
     "fit.params", "unknown parameter 'diffusion_speed'"),
    ('["D"]', "time,cell,chemical,value\n1,0,morphogen,0.1\n1,42,morphogen,0.2\n",
     "data", "cell 42 does not exist"),
    ('["D"]', "time,cell,chemical,value\n", "data.file", "empty data"),
    ('["D"]', "time,cell,chemical,value\n1,0,auxin,0.1\n", "data", "unknown chemical 'auxin'"),
    ('["D"]', "time,cell,chemical,value\n1,0,morphogen,\n", "data.file", "no observations"),
])
def test_bad_fit_file_gives_one_line_error(tmp_path, capsys, params, data, key, msg):
    f = tmp_path / "bad.toml"
    f.write_text(BAD_BASE.format(params=params))
    (tmp_path / "data.csv").write_text(data)
    rc = fit_main([str(f), "--out", str(tmp_path / "out"), "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2
    assert err.count("\n") == 1, err
    assert err.startswith(f"jaxleaf: error: {f}: {key}: "), err
    assert msg in err, err
    assert not (tmp_path / "out").exists()


def test_fit_api_errors_are_fit_errors():
    t = hex_tissue(2, 2, radius=10.0)
    m = Morphogen()
    m.initial_conditions(t)
    data = {"time": [1.0], "cell": [0.0], "chemical": ["morphogen"], "value": [1.0]}
    with pytest.raises(FitError, match="D' has 2 entries"):
        fit(AuxinGrowth(), _auxin_tissue(), data | {"chemical": ["auxin"]}, ["D"])
    with pytest.raises(FitError, match="must be > 0"):
        fit(m, t, data, ["aux_breakdown"], start={"aux_breakdown": -1.0})
    with pytest.raises(FitError, match="before the start time"):
        fit(m, t, data | {"time": [-1.0]}, ["aux_breakdown"])
    assert issubclass(FitError, ValueError)


# ---------------------------------------------------------------------- end to end (slow)
@pytest.mark.slow
@pytest.mark.parametrize("name,true", [
    ("fit_morphogen", {"D": 2.0, "aux_breakdown": 0.05}),
    ("fit_auxin_transport", {"transport": 0.36, "D[0]": 0.01}),
    ("fit_morphogen_growth", {"D": 0.5, "aux_breakdown": 0.05}),
])
def test_cli_recovers_shipped_configs(tmp_path, name, true):
    """`jaxleaf fit configs/<name>.toml --out DIR` from the committed synthetic data: every rate
    within 2 %, the plots written."""
    import csv

    out = tmp_path / "fit"
    rc = fit_main([str(REPO / "configs" / f"{name}.toml"), "--out", str(out), "--quiet"])
    assert rc == 0
    for f in ("params.csv", "correlation.csv", "loss.csv", "loss.png", "predictions.csv",
              "predicted_vs_observed.png", "summary.txt", "fit.toml"):
        assert (out / f).is_file() and (out / f).stat().st_size > 0, f
    with open(out / "params.csv") as fh:
        got = {r["name"]: float(r["value"]) for r in csv.DictReader(fh)}
    for k, v in true.items():
        assert got[k] == pytest.approx(v, rel=0.02), (k, got)


@pytest.mark.slow
def test_multistart_batch_finds_the_truth(morph):
    t, truth, start, clean, _ = morph
    res = fit_batch(start, t, clean, ["D", "aux_breakdown"], n_starts=3, spread=3.0,
                    learning_rate=0.1, steps=300, uncertainty=False)
    best = min(res, key=lambda r: r.loss)
    np.testing.assert_allclose(best.values, [2.0, 0.05], rtol=0.02)


@pytest.mark.slow
def test_notebook_runs():
    """notebooks/fit_chemistry.ipynb end to end at a small size (nbclient, python3 kernel of the
    test's interpreter)."""
    nbformat = pytest.importorskip("nbformat")
    nbclient = pytest.importorskip("nbclient")
    from jupyter_client.kernelspec import KernelSpecManager

    nb = nbformat.read(REPO / "notebooks" / "fit_chemistry.ipynb", as_version=4)
    spec = KernelSpecManager().get_kernel_spec("python3")
    if Path(spec.argv[0]).resolve() != Path(sys.executable).resolve() and \
            spec.argv[0] not in ("python", "python3"):
        pytest.skip(f"kernel python3 runs {spec.argv[0]}, not {sys.executable}")
    env_path = str(Path(sys.executable).parent) + os.pathsep + os.environ.get("PATH", "")
    os.environ["PATH"] = env_path
    os.environ["JAXLEAF_NOTEBOOK_SMALL"] = "1"
    client = nbclient.NotebookClient(nb, timeout=300, kernel_name="python3",
                                     resources={"metadata": {"path": str(REPO / "notebooks")}})
    client.execute()
    outs = "".join(o.get("text", "") for c in nb.cells if c.cell_type == "code"
                   for o in c.get("outputs", []))
    assert "recovered" in outs, outs[-2000:]
