"""Fitting (jaxleaf.fitting, jaxleaf fit): gradients vs finite differences, recovery of known
rates, padding, growth-history replay, data matching, one-line errors, the notebook.

float64 throughout. Compiles are shared through module-scoped problems of equal shapes.
"""


import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import REPO

import jaxleaf  # noqa: F401  (float64)
from jaxleaf import MechParams, Simulation, TopologyOptions, grid, hex_tissue, pack
from jaxleaf.chemistry.solver import Chemistry
from jaxleaf.fitting import (
    FitError,
    build_targets,
    fit,
    fit_batch,
    read_data,
    record_history,
    replay,
    setup,
    synthetic_columns,
    write_data_csv,
)
from jaxleaf.fitting.cli import main as fit_main
from jaxleaf.fitting.data import _device_targets, centroids
from jaxleaf.fitting.params import _starts, get_values
from jaxleaf.fitting.problem import _value_and_grad
from jaxleaf.mechanics.growth import ConstantGrowth
from jaxleaf.models import AuxinGrowth, Morphogen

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
    """Two data sets fitted at once (vmapped LM): exact data recovered within 1e-6, 3 % noisy data
    within 3 reported standard errors; starting a factor 5 away. The noise is relative
    (multiplicative), so the loss is on log concentrations, where it is homoscedastic as the
    Gauss-Newton error estimate assumes."""
    t, truth, start, clean, noisy = morph
    res = fit_batch(start, t, None, ["D", "aux_breakdown"], datasets=[clean, noisy],
                    loss="log_mse")
    true = np.array([2.0, 0.05])
    ok, nz = res
    assert ok.start == pytest.approx([0.4, 0.25])
    np.testing.assert_allclose(ok.values, true, rtol=1e-6)
    assert ok.stopped == "converged" and nz.stopped == "converged"
    se = nz.uncertainty.stderr
    assert np.all(np.isfinite(se)) and np.all(se / true < 0.2), se
    assert np.all(np.abs(nz.values - true) < 3 * se), (nz.values, se)
    assert np.all(nz.uncertainty.identifiable)
    assert nz.uncertainty.correlation.shape == (2, 2)
    # the noisy fit's residual variance estimates the noise (3 % relative = 0.03 in log)
    assert nz.uncertainty.residual_variance == pytest.approx(0.03 ** 2, rel=0.5)
    assert not nz.uncertainty.sigma_given
    assert "no sigma column; assumed equal in log (relative noise)" in nz.summary()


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
    assert h.replay.states.graph.cell_mask.shape == (4, h.capacity)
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
    ('["D"]\nprofile = ["aux_breakdown"]', "time,cell,chemical,value\n1,0,morphogen,0.1\n",
     "fit.profile", "'aux_breakdown' is not fitted"),
    ('["D"]\noptimizer = "newton"', "time,cell,chemical,value\n1,0,morphogen,0.1\n",
     "fit.optimizer", "'newton' is not one of auto, lm, bfgs"),
    ('["D"]\nloss = "huber"\noptimizer = "lm"', "time,cell,chemical,value\n1,0,morphogen,0.1\n",
     "fit.optimizer", "'lm' needs a least-squares loss"),
    ('["D"]\ngtol = -1.0', "time,cell,chemical,value\n1,0,morphogen,0.1\n",
     "fit.gtol", "must be > 0"),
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
    """`jaxleaf fit configs/<name>.toml --out DIR` from the committed synthetic data (2 % noise,
    sigma column): converged (exit 0), every rate within 4 standard errors and 3 % of the
    truth, the plots written (and the profiles where the config asks for them); each profile's
    95 % interval within 10 % of its width of the Gauss-Newton one (these fits are nearly
    linear)."""
    import csv

    out = tmp_path / "fit"
    rc = fit_main([str(REPO / "configs" / f"{name}.toml"), "--out", str(out), "--quiet"])
    assert rc == 0
    files = ["params.csv", "correlation.csv", "loss.csv", "loss.png", "predictions.csv",
             "predicted_vs_observed.png", "summary.txt", "fit.toml"]
    profiled = name != "fit_morphogen_growth"
    files += ["profile.csv", "profile.png"] if profiled else []
    for f in files:
        assert (out / f).is_file() and (out / f).stat().st_size > 0, f
    assert "stopped: converged" in (out / "summary.txt").read_text()
    with open(out / "params.csv") as fh:
        rows = {r["name"]: r for r in csv.DictReader(fh)}
    for k, v in true.items():
        got, se = float(rows[k]["value"]), float(rows[k]["stderr"])
        assert abs(got - v) < 4 * se and got == pytest.approx(v, rel=0.03), (k, rows[k])
        if profiled:
            lo, hi = float(rows[k]["profile_lo"]), float(rows[k]["profile_hi"])
            width = 2 * 1.96 * se
            assert abs(lo - (got - 1.96 * se)) < 0.1 * width, rows[k]
            assert abs(hi - (got + 1.96 * se)) < 0.1 * width, rows[k]


@pytest.mark.slow
def test_multistart_batch_finds_the_truth(morph):
    """Multi-start (vmapped LM): every start converges to the exact-data optimum, and the
    summary counts them."""
    from jaxleaf.fitting import best_of

    t, truth, start, clean, _ = morph
    res = fit_batch(start, t, clean, ["D", "aux_breakdown"], n_starts=3, spread=3.0,
                    uncertainty=False)
    best = best_of(res)
    np.testing.assert_allclose(best.values, [2.0, 0.05], rtol=1e-6)
    assert all(r.converged for r in res)
    assert best.n_at_best == 3
    assert "3 starts, 3 converged, 3 reached the best optimum" in best.summary()


# ---------------------------------------------------------------------- issue 17: convergence
# Data made without the fit module: jaxleaf.integrate at the truth, one leg per data time, then
# multiplicative Gaussian noise with a seed and its standard deviation as a sigma column.
def _config(name):
    from jaxleaf.fitting.config import load_fit, prepare

    cfg = load_fit(REPO / "configs" / f"{name}.toml")
    model, tissue, chem = prepare(cfg)
    return cfg, model, tissue, chem


def _truth(cfg, model, truth):
    from jaxleaf.models import get_model

    merged = dict(cfg.scene.data.get("model", {}))
    merged.update(truth)
    return get_model(model.name).from_params(merged)


def _integrate_clean(model, tissue, times, chemical):
    """``(T, n_cells)`` true concentrations of ``chemical`` at ``times`` (jaxleaf.integrate)."""
    chem = Chemistry(model)
    chem.bind(tissue)
    state = pack(tissue, headroom=1.0)
    fields = chem.fields(tissue, state.graph.cell_mask.shape[0])
    c, w, t0 = state.data.chem, state.data.wall_chem, float(tissue.time)
    k = list(model.cell_chemicals).index(chemical)
    out = []
    for t1 in times:
        sol = jaxleaf.integrate(model, state, t1, t0=t0, chem=c, wall_chem=w, fields=fields,
                                rtol=1e-11, atol=1e-14, max_steps=1 << 16)
        assert bool(sol.ok)
        c, w, t0 = sol.chem, sol.wall_chem, t1
        out.append(np.asarray(c)[: tissue.n_cells, k])
    return np.asarray(out)


def _noisy(clean, times, chemical, noise, seed, sigma=True):
    rng = np.random.default_rng(seed)
    T, n = clean.shape
    cols = {"time": np.repeat(np.asarray(times, float), n), "cell": np.tile(np.arange(n), T),
            "chemical": np.asarray([chemical] * (T * n), object),
            "value": (clean * (1 + noise * rng.standard_normal(clean.shape))).ravel()}
    if sigma:
        cols["sigma"] = noise * np.abs(clean).ravel()
    return {k: np.asarray(v, object if k == "chemical" else float) for k, v in cols.items()}


def _recovery_and_coverage(name, truth, chemical, n_seeds=20, seed0=100):
    """``n_seeds`` noisy data sets fitted at once (vmapped LM) from the config's start."""
    cfg, model, tissue, chem = _config(name)
    times = [float(x) for x in cfg.synthetic["times"]]
    clean = _integrate_clean(_truth(cfg, model, truth), tissue, times, chemical)
    data = [_noisy(clean, times, chemical, 0.02, seed0 + s) for s in range(n_seeds)]
    res = fit_batch(model, tissue, None, cfg.fit["params"], datasets=data, chemistry=chem)
    return res


@pytest.mark.parametrize("name,truth,true,chemical", [
    pytest.param("fit_morphogen", {"D": [1.1], "aux_breakdown": 0.08}, [1.1, 0.08],
                 "morphogen", id="fig3_morphogen", marks=pytest.mark.slow),
    pytest.param("fit_auxin_transport", {"transport": 0.36, "D": [0.01, 0.0]}, [0.36, 0.01],
                 "auxin", id="fig5_pin_transport", marks=pytest.mark.slow),
])
def test_recovery_within_4_se_and_2_se_coverage(name, truth, true, chemical):
    """Issue 17: 20 data sets with 2 % multiplicative noise and a sigma column, made by
    jaxleaf.integrate (not make_synthetic), fitted from the config's start (a factor 5 off) with
    the default solver: every fit converged; the first 10 within 4 reported standard errors of
    the truth; the 2-s.e. interval covers the truth in 15-20 of 20 for each parameter (95 %
    nominal); chi-square per degree of freedom near 1 on average (sigma is right)."""
    res = _recovery_and_coverage(name, truth, chemical)
    true = np.asarray(true)
    assert all(r.stopped == "converged" and r.ok and r.solver == "lm" for r in res), \
        [(r.stopped, r.convergence) for r in res]
    vals = np.stack([r.values for r in res])
    se = np.stack([r.uncertainty.stderr for r in res])
    z = np.abs(vals - true) / se
    assert np.all(z[:10] < 4), z
    covered = (z < 2).sum(axis=0)
    assert np.all((covered >= 15) & (covered <= 20)), covered
    chi = np.asarray([r.uncertainty.chi2_per_dof for r in res])
    assert abs(chi.mean() - 1) < 0.1, chi
    assert all(r.uncertainty.sigma_given and r.uncertainty.reliable for r in res)


@pytest.fixture(scope="module")
def shipped_morphogen():
    return _config("fit_morphogen")


def test_far_start_converges(shipped_morphogen):
    """Issue 17: from a factor 10 off in both rates (D x 10, decay / 10) the default solver
    converges (stopped "converged") to the same optimum as from the config's start."""
    cfg, model, tissue, chem = shipped_morphogen
    near = fit(model, tissue, cfg.data_file, ["D", "aux_breakdown"], chemistry=chem,
               uncertainty=False)
    far = fit(model, tissue, cfg.data_file, ["D", "aux_breakdown"], chemistry=chem,
              start={"D": 20.0, "aux_breakdown": 0.005}, uncertainty=False)
    assert near.stopped == "converged" and far.stopped == "converged", far.convergence
    assert far.ok and far.convergence.grad <= far.convergence.gtol
    assert far.convergence.step <= far.convergence.xtol
    np.testing.assert_allclose(far.values, near.values, rtol=1e-5)
    assert far.loss == pytest.approx(near.loss, rel=1e-8)


def test_fit_that_cannot_converge_says_so(shipped_morphogen, tmp_path, capsys):
    """Issue 17: 2 iterations from a factor 5 off cannot converge: stopped "max_steps",
    ok false, a WARNING line, standard errors marked unreliable; the CLI exits 1 and still
    writes its outputs."""
    cfg, model, tissue, chem = shipped_morphogen
    r = fit(model, tissue, cfg.data_file, ["D", "aux_breakdown"], chemistry=chem, steps=2)
    assert r.stopped == "max_steps" and not r.ok and r.steps == 2
    assert not r.uncertainty.reliable
    text = r.summary()
    assert "WARNING: the fit did not converge (stopped: max_steps" in text
    assert "UNRELIABLE" in text
    out = tmp_path / "fit"
    rc = fit_main([str(REPO / "configs" / "fit_morphogen.toml"), "--out", str(out), "--quiet",
                   "--set", "fit.steps=2", "--set", "fit.profile=[]"])
    printed = capsys.readouterr().out
    assert rc == 1
    assert "stopped: max_steps" in printed and "WARNING" in printed
    assert (out / "params.csv").is_file()


def test_default_cli_fit_converges_with_chi_square(tmp_path, capsys):
    """The shipped Fig. 3 fit (2 % noise, sigma column) with its defaults: converged with LM,
    within 4 s.e. of the [synthetic] truth, chi-square per dof reported; exit 0."""
    import csv

    out = tmp_path / "fit"
    rc = fit_main([str(REPO / "configs" / "fit_morphogen.toml"), "--out", str(out), "--quiet",
                   "--set", "fit.profile=[]"])
    printed = capsys.readouterr().out
    assert rc == 0, printed
    assert "stopped: converged" in printed and "of lm" in printed
    assert "chi2/dof" in printed and "WARNING" not in printed
    with open(out / "params.csv") as fh:
        rows = {r["name"]: r for r in csv.DictReader(fh)}
    for k, v in {"D": 2.0, "aux_breakdown": 0.05}.items():
        assert abs(float(rows[k]["value"]) - v) < 4 * float(rows[k]["stderr"]), rows[k]
        assert rows[k]["reliable"] == "True"


@pytest.mark.slow
def test_bfgs_reaches_the_lm_optimum(shipped_morphogen):
    """optimistix's BFGS (the "auto" choice for losses LM cannot take, or > 12 parameters) on
    the shipped Fig. 3 data stops "converged" (gradient and step tests) at LM's optimum."""
    cfg, model, tissue, chem = shipped_morphogen
    lm = fit(model, tissue, cfg.data_file, ["D", "aux_breakdown"], chemistry=chem,
             uncertainty=False)
    bf = fit(model, tissue, cfg.data_file, ["D", "aux_breakdown"], chemistry=chem,
             optimizer="bfgs", uncertainty=False)
    assert bf.stopped == "converged" and bf.ok, bf.convergence
    assert bf.convergence.solver == "bfgs" and bf.convergence.grad <= bf.convergence.gtol
    np.testing.assert_allclose(bf.values, lm.values, rtol=1e-5)
    assert bf.loss == pytest.approx(lm.loss, rel=1e-8)


@pytest.mark.slow
def test_adam_with_the_old_defaults_stalls_and_says_so(shipped_morphogen):
    """Issue 17's report: Adam (peak learning rate 0.1, warm-up cosine, 400 steps, the
    stalled-loss rule) on the shipped Fig. 3 data stops early above the optimum; it is now
    reported as "stalled" with ok false, not as convergence, and the LM optimum is lower."""
    cfg, model, tissue, chem = shipped_morphogen
    adam = fit(model, tissue, cfg.data_file, ["D", "aux_breakdown"], chemistry=chem,
               optimizer="adam", learning_rate=0.1, steps=400, tol=1e-9, uncertainty=False)
    lm = fit(model, tissue, cfg.data_file, ["D", "aux_breakdown"], chemistry=chem,
             uncertainty=False)
    assert adam.stopped == "stalled" and not adam.ok, adam.convergence
    assert adam.convergence.grad > adam.convergence.gtol
    assert "WARNING: the fit did not converge (stopped: stalled" in adam.summary()
    assert lm.converged and lm.loss < adam.loss


def test_optimum_at_a_bound_converges(shipped_morphogen):
    """The projected gradient: with the decay bounded to [0.1, 1] (the data's optimum, 0.05,
    lies below), the fit converges with the decay at its lower bound and says so."""
    cfg, model, tissue, chem = shipped_morphogen
    r = fit(model, tissue, cfg.data_file, ["D", "aux_breakdown"], chemistry=chem,
            bounds={"aux_breakdown": [0.1, 1.0]}, uncertainty=False)
    assert r.stopped == "converged", r.convergence
    assert r.convergence.at_bound == ("aux_breakdown",)
    assert r.values[1] == pytest.approx(0.1, rel=1e-5)
    assert "at a bound" in r.summary()


# ---------------------------------------------------------------------- issue 21: the fit CLI
def test_fit_cli_set_paths_and_blame_subprocess(tmp_path):
    """Issue 21 in real processes: a relative ``--set data.file`` is resolved against the
    working directory (not the fit file's folder) and a missing one is blamed on ``--set``; a bad
    ``--set`` value names ``--set``; both one line, exit 2."""
    from test_fit_shape import jaxleaf_process

    cfg = REPO / "configs" / "fit_morphogen.toml"
    p = jaxleaf_process(["fit", cfg, "--out", tmp_path / "a", "--set",
                         "data.file=configs/data/missing.csv"])
    assert p.returncode == 2, p.stderr
    line = p.stderr.strip()
    assert "\n" not in line and "Traceback" not in line
    assert f"--set data.file: no such data file: {REPO / 'configs' / 'data' / 'missing.csv'}" \
        in line, line
    p = jaxleaf_process(["fit", cfg, "--out", tmp_path / "b", "--set", "fit.steps=abc"])
    assert p.returncode == 2
    assert p.stderr.strip() == (f"jaxleaf: error: {cfg}: --set fit.steps: expected int, got str "
                                "'abc'"), p.stderr


@pytest.mark.slow  # ~35 s idle (the fit compiles before the first iteration), 145 s loaded
def test_fit_cli_ctrl_c_saves_the_best_so_far_subprocess(tmp_path):
    """Issue 21: Ctrl-C (SIGINT) during the iterations of ``jaxleaf fit``: exit 130, one line
    saying what was saved, no traceback; params.csv (the best point so far) and loss.csv (the
    trace) written; the summary says "interrupted". The command line's relative ``--set
    data.file`` (from the repository root) is found, and the output paths are spaced
    ("predicted_png: ")."""
    import signal
    import time

    from test_fit_shape import jaxleaf_process

    out = tmp_path / "fit"
    p = jaxleaf_process(["fit", "configs/fit_morphogen.toml", "--out", out,
                         "--set", "data.file=configs/data/fit_morphogen.csv",
                         "--set", 'fit.optimizer="adam"', "--set", "fit.steps=10000000",
                         "--set", "fit.profile=[]"], popen=True)
    seen = ""
    t0 = time.time()
    while "fit step 1/" not in seen and time.time() - t0 < 240:
        line = p.stderr.readline()
        if not line:
            break
        seen += line
    assert "fit step 1/" in seen, seen
    time.sleep(0.5)
    p.send_signal(signal.SIGINT)
    stdout, stderr = p.communicate(timeout=120)
    assert p.returncode == 130, stderr
    assert "Traceback" not in stderr
    last = stderr.strip().splitlines()[-1]
    assert last.startswith("jaxleaf: interrupted: saved the best parameters so far"), stderr
    assert "stopped: interrupted" in stdout
    assert (out / "params.csv").is_file() and (out / "loss.csv").is_file()
    assert len((out / "loss.csv").read_text().splitlines()) >= 2
    assert "predicted_png: " in stdout and "output: " in stdout
