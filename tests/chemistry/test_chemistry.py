"""The reaction-transport solver (jaxleaf.chemistry.solver): physics, numerics, errors, transforms.

All in float64 (``import jaxleaf`` enables it); tissues are small so each test stays fast.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import CONFIGS, REPO

import jaxleaf  # noqa: F401  (float64)
from jaxleaf import MechParams, grid, hex_tissue, pack
from jaxleaf.chemistry import solver as _solver
from jaxleaf.chemistry.solver import (
    Chemistry,
    ChemistryError,
    integrate,
    solve_chemistry,
)
from jaxleaf.mechanics.growth import ConstantGrowth
from jaxleaf.mechanics.simulate import (
    MechanicsOptions,
    Simulation,
    SimulationError,
    TopologyOptions,
)
from jaxleaf.models import MODELS, AbstractModel, Diffusion, Morphogen, Venation, get_model, param


def _chain_system(t, D, k, s, physical=True):
    """Exact steady state of source-decay-diffusion on tissue ``t``: the linear system
    ``sum_j L_ij D (c_j - c_i) + w_i (s_i - k c_i) = 0`` with ``w = area`` (physical) or 1."""
    n = t.n_cells
    topo = t.topology
    d = t.pos[topo.he_next] - t.pos[topo.he_node]
    ln = np.hypot(d[:, 0], d[:, 1]) * (topo.he_side == 0)
    L = np.bincount(topo.he_wall, ln, minlength=len(topo.wall_keys))
    M = np.zeros((n, n))
    for w, (i, j, _) in enumerate(topo.wall_keys):
        if j < 0:
            continue
        g = D * L[w]
        M[i, i] -= g
        M[j, j] -= g
        M[i, j] += g
        M[j, i] += g
    wgt = t.areas() if physical else np.ones(n)
    M -= np.diag(wgt * k)
    return np.linalg.solve(M, -wgt * s)


@pytest.mark.parametrize("convention", ["physical", "virtualleaf"])
def test_steady_state_source_decay_chain(convention):
    """A chain of 8 cells, source in the end cell: the solve converges to the exact solution of
    the discrete linear system (1e-6 relative), in both conventions."""
    t = grid(8, 1, size=10.0)
    D, k = (0.5, 0.05) if convention == "physical" else (0.05, 0.5)
    m = Morphogen(D=(D,), aux_breakdown=k, leaf_tip_source=1.0)
    chem = Chemistry(m, rd_dt=600.0, rtol=1e-10, atol=1e-12, convention=convention)
    chem.initial_conditions(t, direction=(-1.0, 0.0))
    assert t.cell["source"][0] == 1 and t.cell["source"].sum() == 1
    s, info = chem.solve(pack(t), step=0, tissue=t)
    exact = _chain_system(t, D, k, t.cell["source"], physical=convention == "physical")
    got = np.asarray(s.data.chem[: t.n_cells, 0])
    np.testing.assert_allclose(got, exact, rtol=1e-6)
    assert exact[0] / exact[-1] > 100  # a real gradient, not a flat profile
    assert float(s.data.time) == pytest.approx(600.0)
    assert info["ode_steps"] > 0


def test_conservation_over_growth_and_divisions():
    """Diffusion only, no sources/sinks, closed (no-flux) outside: the total amount sum(c * area)
    of the *initial* tissue (step 0) is conserved through the first relaxation, every later one
    (dilution), 25+ divisions (daughters share by area) and the solves themselves (Runge-Kutta
    preserves linear invariants). Before the dilution reference was taken at bind time, the first
    step lost 6.5 % of the amount here."""
    t = hex_tissue(3, 3, radius=10.0)
    rng = np.random.default_rng(0)
    model = Diffusion(D=(0.05,))
    chem = Chemistry(model, rd_dt=5.0)
    chem.initial_conditions(t)
    t.chem = rng.uniform(0.5, 2.0, (t.n_cells, 1))
    total0 = float(np.sum(t.chem[:, 0] * t.areas()))
    sim = Simulation(t, params=MechParams(mc_stepsize=1.0),
                     mechanics=MechanicsOptions(criterion="fixed", max_sweeps=20),
                     topology=TopologyOptions(), housekeeping=ConstantGrowth(
                         cell_expansion_rate=100.0), chemistry=chem, seed=3)
    totals, divisions = [], 0
    for _ in range(60):
        rec = sim.step()
        divisions += rec["divisions"]
        totals.append(float(np.sum(t.chem[:, 0] * t.areas())))
        if divisions >= 25:
            break
    assert divisions >= 25, divisions
    totals = np.asarray(totals)
    np.testing.assert_allclose(totals, total0, rtol=1e-9)
    assert np.ptp(t.chem[:, 0]) > 0  # not trivially uniform


@pytest.mark.slow  # default tier under 10 min: moved here, run by make test-slow
def test_conservation_from_a_leafml_file():
    """A tissue read from VirtualLeaf's LeafML file (auxin_growth.xml: 4 cells, its stored auxin
    concentrations as the one chemical of a closed diffusion model) grown through divisions:
    the amount of the file's state, at the file's geometry, is conserved from step 0."""

    from jaxleaf import read_leafml

    t = read_leafml(REPO / "configs" / "leaves" / "auxin_growth.xml.gz")
    c0 = t.chem[:, :1].copy()
    chem = Chemistry(Diffusion(D=(0.05,)), rd_dt=5.0)
    chem.initial_conditions(t)  # names the chemical "c", walls empty
    t.chem = c0
    total0 = float(np.sum(c0[:, 0] * t.areas()))
    sim = Simulation(t, params=MechParams(mc_stepsize=1.0),
                     mechanics=MechanicsOptions(criterion="fixed", max_sweeps=20),
                     topology=TopologyOptions(), housekeeping=ConstantGrowth(
                         cell_expansion_rate=100.0), chemistry=chem, seed=1)
    a_start = t.areas().sum()
    for _ in range(12):
        sim.step()
        assert float(np.sum(t.chem[:, 0] * t.areas())) == pytest.approx(total0, rel=1e-9)
    assert t.n_cells > 4 and t.areas().sum() > 1.2 * a_start  # it grew and divided


def test_unbound_chemistry_with_dilution_is_an_error():
    """Without bind, the amounts of the initial tissue are unknown: the first solve refuses
    (it used to take its reference after the first relaxation, losing that area change)."""
    t = hex_tissue(2, 2, radius=10.0)
    m = Diffusion(D=(0.05,))
    m.initial_conditions(t)
    chem = Chemistry(m, rd_dt=1.0)
    with pytest.raises(ChemistryError, match="step 3.*bind"):
        chem.solve(pack(t), step=3, tissue=t)
    Chemistry(m, rd_dt=1.0, dilution=False).solve(pack(t), step=3, tissue=t)  # no reference needed


def test_degenerate_cell_or_wall_is_an_error_naming_it():
    """A live cell of non-positive area or a live wall of zero length has undefined fluxes: the
    solve fails naming the cell or wall and the step (instead of giving it zero flux)."""
    t = grid(3, 1, size=10.0)
    chem = Chemistry(Diffusion(D=(0.05,)), rd_dt=1.0)
    chem.initial_conditions(t)
    t.chem[:, 0] = [1.0, 2.0, 3.0]
    # collapse the right-hand cell 2 onto a segment: area 0, its top and bottom walls length 0
    ring = np.asarray(t.cells[2])
    xs = t.pos[ring, 0]
    right = ring[xs > xs.min() + 1e-9]
    t.pos[right, 0] = xs.min()
    t.touch()
    with pytest.raises(ChemistryError) as ei:
        chem.solve(pack(t), step=7, tissue=t)
    msg = str(ei.value)
    assert "step 7" in msg and "cells [2]" in msg and "non-positive area" in msg
    assert "\n" not in msg
    assert not bool(integrate(chem.model, pack(t), 1.0).ok)  # the pure API flags it too
    # the wall between cells 0 and 1 shrunk to a point (both cells stay triangles of area 50)
    t = grid(2, 1, size=10.0)
    chem.initial_conditions(t)
    shared = sorted(set(t.cells[0]) & set(t.cells[1]))
    t.pos[shared] = t.pos[shared].mean(axis=0)
    assert np.all(t.areas() > 0)
    with pytest.raises(ChemistryError) as ei:
        chem.solve(pack(t), step=2, tissue=t)
    msg = str(ei.value)
    assert "step 2" in msg and "(between cells [(0, 1)])" in msg and "zero length" in msg
    assert not bool(integrate(chem.model, pack(t), 1.0).ok)


def test_pin_conserved_between_membranes_and_cytosol():
    """Tutorial 5 makes and breaks no PIN: membrane + cytosolic PIN is conserved (and auxin enters
    through the source walls meanwhile)."""
    t = hex_tissue(4, 4, radius=10.0)
    m = Venation(D=(0.01, 0.0), leaf_tip_source=0.01)
    chem = Chemistry(m, rd_dt=100.0, rtol=1e-9, atol=1e-12)
    chem.initial_conditions(t)
    rng = np.random.default_rng(1)
    t.chem[:, 0] = rng.uniform(0.0, 0.5, t.n_cells)
    t.chem[:, 1] = rng.uniform(0.5, 1.5, t.n_cells)
    s0 = pack(t)
    a = t.areas()

    def total_pin(s):
        return float(np.sum(np.asarray(s.data.chem[: t.n_cells, 1]) * a)
                     + np.sum(s.data.wall_chem[..., 0]))

    s1, _ = chem.solve(s0, 0, tissue=t)
    assert float(np.sum(s1.data.wall_chem)) > 0.1  # PIN did move to the membranes
    assert total_pin(s1) == pytest.approx(total_pin(s0), rel=1e-10)


def test_concentrations_stay_non_negative():
    """Venation from zero, with sources: every cell and wall value stays >= 0."""
    t = hex_tissue(4, 4, radius=10.0)
    chem = Chemistry(Venation(D=(0.01, 0.0), leaf_tip_source=0.01), rd_dt=200.0)
    chem.initial_conditions(t)
    s, _ = chem.solve(pack(t), 0, tissue=t)
    C = t.n_cells
    assert np.min(np.asarray(s.data.chem[:C])) >= -1e-12
    assert np.min(np.asarray(s.data.wall_chem)) >= -1e-12
    assert np.max(np.asarray(s.data.chem[:C, 0])) > 0


def _small_linear_problem():
    t = grid(4, 1, size=1.0)
    m = Morphogen(D=(1.0,), aux_breakdown=0.5, leaf_tip_source=1.0)
    m.initial_conditions(t, direction=(-1.0, 0.0))
    t.chem[:, 0] = [0.1, 0.4, 0.9, 0.2]
    fields = {"source": jnp.zeros(pack(t).graph.cell_mask.shape[0]).at[0].set(1.0)}
    return t, m, pack(t), fields


@pytest.mark.parametrize("solver,order", [("tsit5", 5), ("heun", 2)])
def test_measured_convergence_order(solver, order):
    """Fixed step sizes: the error against a Dopri8 reference falls like dt^order (Tsit5 reaches
    its asymptotic rate 5 from above on this linear problem: 6.0, 5.7, 5.4 for dt 0.2 .. 0.025)."""
    t, m, s, fields = _small_linear_problem()
    ref = integrate(m, s, 2.0, fields=fields, solver="dopri8", rtol=1e-13, atol=1e-15,
                    max_steps=100_000).chem
    dts = [0.1, 0.05, 0.025] if solver == "tsit5" else [0.05, 0.025, 0.0125]
    errs = []
    for h in dts:
        sol = integrate(m, s, 2.0, fields=fields, solver=solver, fixed_dt=h, max_steps=1000)
        assert bool(sol.ok)
        errs.append(float(jnp.max(jnp.abs(sol.chem - ref))))
    rates = np.log2(np.asarray(errs[:-1]) / np.asarray(errs[1:]))
    assert abs(rates[-1] - order) < 0.5 and np.all(rates > order - 0.5), (errs, rates)


def test_vmap_over_parameter_sets_matches_individual_solves():
    t = hex_tissue(3, 3, radius=10.0)
    t.chem = np.random.default_rng(2).uniform(0, 1, (t.n_cells, 1))
    t.chem_names = ("c",)
    s = pack(t)
    Ds = jnp.array([0.01, 0.05, 0.2])
    ks = jnp.array([0.0, 0.02, 0.1])
    batch = Diffusion(D=Ds[:, None], aux_breakdown=ks)

    def run(m):
        return integrate(m, s, 30.0, rtol=1e-9, atol=1e-12)

    out = eqx.filter_vmap(run)(batch)
    assert bool(jnp.all(out.ok))
    for i in range(3):
        one = run(Diffusion(D=(Ds[i],), aux_breakdown=ks[i]))
        np.testing.assert_allclose(out.chem[i], one.chem, rtol=1e-8, atol=1e-11)


@pytest.mark.slow  # 19 s: out of the default tier (fitting tests check gradients there)
def test_gradient_matches_central_differences():
    """d/d(parameters) and d/d(initial conditions) of a scalar of the solved state, through
    diffrax's RecursiveCheckpointAdjoint, against central finite differences (float64)."""
    t, m, s, fields = _small_linear_problem()
    wts = jnp.array([1.0, -0.5, 2.0, 0.3])

    def loss(model, c0):
        c, _ = solve_chemistry(model, s, 1.5, chem=c0, fields=fields, fixed_dt=0.05,
                               solver="tsit5", max_steps=100)
        return jnp.sum(c[:4, 0] * wts)

    c0 = s.data.chem
    gm, gc = eqx.filter_grad(loss)(m, c0), jax.grad(loss, argnums=1)(m, c0)
    h = 1e-6
    for name in ("aux_breakdown", "leaf_tip_source"):
        v = getattr(m, name)
        up = eqx.tree_at(lambda mm: getattr(mm, name), m, v + h)
        dn = eqx.tree_at(lambda mm: getattr(mm, name), m, v - h)
        fd = (loss(up, c0) - loss(dn, c0)) / (2 * h)
        assert float(getattr(gm, name)) == pytest.approx(float(fd), rel=1e-6, abs=1e-9)
    up = eqx.tree_at(lambda mm: mm.D, m, m.D + h)
    dn = eqx.tree_at(lambda mm: mm.D, m, m.D - h)
    assert float(gm.D[0]) == pytest.approx(float((loss(up, c0) - loss(dn, c0)) / (2 * h)),
                                           rel=1e-6)
    for i in range(4):
        e = jnp.zeros_like(c0).at[i, 0].set(h)
        fd = (loss(m, c0 + e) - loss(m, c0 - e)) / (2 * h)
        assert float(gc[i, 0]) == pytest.approx(float(fd), rel=1e-6, abs=1e-9)
    assert np.all(np.isfinite(np.asarray(gc)))  # padded rows included: finite (zero)
    np.testing.assert_array_equal(np.asarray(gc[4:]), 0.0)


class _BlowUp(AbstractModel):
    """dx/dt = rate * x^2: finite-time blow-up at t = 1 / (rate x0)."""

    name = "blowup"
    cell_chemicals = ("x",)
    rate: jnp.ndarray = param(1.0)

    def cell_dynamics(self, c, cell):
        return self.rate * c * c


def test_failed_solve_raises_chemistry_error_naming_step_cells_chemical():
    t = grid(3, 2, size=10.0)
    m = _BlowUp()
    chem = Chemistry(m, rd_dt=5.0, max_steps=256)
    chem.initial_conditions(t)
    t.chem[4, 0] = 1.0  # blows up at t = 1 in cell 4 only
    with pytest.raises(ChemistryError) as ei:
        chem.solve(pack(t), step=7, tissue=t)
    msg = str(ei.value)
    assert "step 7" in msg and "[4]" in msg and "'x'" in msg, msg
    assert isinstance(ei.value, SimulationError)
    # Too few steps for a healthy problem: also an error (never a silent partial result).
    t2 = grid(3, 2, size=10.0)
    chem2 = Chemistry(Diffusion(D=(1.0,)), rd_dt=100.0, max_steps=2)
    chem2.initial_conditions(t2)
    t2.chem[0, 0] = 1.0
    with pytest.raises(ChemistryError, match="step 3.*maximum number of solver steps"):
        chem2.solve(pack(t2), step=3, tissue=t2)


def test_padded_capacity_does_not_change_the_solution():
    """The same tissue at two capacities: same solution and the same step sequence (masked RMS
    norm: padding does not loosen the tolerance)."""
    t = hex_tissue(4, 4, radius=10.0)
    chem = Chemistry(Venation(D=(0.01, 0.0), leaf_tip_source=0.01), rd_dt=100.0, rtol=1e-7)
    chem.initial_conditions(t)
    s1 = pack(t)
    cap = s1.capacity
    s2 = pack(t, cap._replace(C=4 * cap.C, W=4 * cap.W))
    assert s2.graph.cell_mask.shape[0] == 4 * s1.graph.cell_mask.shape[0]
    a, ia = chem.solve(s1, 0, tissue=t)
    b, ib = chem.solve(s2, 0, tissue=t)
    assert ia["ode_steps"] == ib["ode_steps"]
    C, W = t.n_cells, len(t.topology.wall_keys)
    np.testing.assert_allclose(a.data.chem[:C], b.data.chem[:C], rtol=1e-10, atol=1e-14)
    np.testing.assert_allclose(a.data.wall_chem[:W], b.data.wall_chem[:W], rtol=1e-10,
                               atol=1e-14)
    assert float(jnp.max(jnp.abs(b.data.chem[C:]))) == 0.0


def test_changing_a_rate_or_stepping_does_not_recompile(monkeypatch):
    """The growth-loop solve traced once: a new rate (set with ``eqx.tree_at``) and later steps
    reuse it. A fresh jit of the solve's body, wrapped in ``eqx.debug.assert_max_traces``,
    stands in for ``_solve_step``: a second trace raises RuntimeError."""
    counted = eqx.debug.assert_max_traces(_solver.chemistry_stage, max_traces=1)
    monkeypatch.setattr(_solver, "_solve_step", eqx.filter_jit(counted))
    t = grid(3, 3, size=10.0)
    m = Morphogen(D=(0.1,))
    chem = Chemistry(m, rd_dt=2.0)
    chem.initial_conditions(t)
    s = pack(t)
    s, _ = chem.solve(s, 0, tissue=t)
    assert eqx.debug.get_num_traces(counted) == 1
    chem.model = eqx.tree_at(lambda mm: (mm.D, mm.aux_breakdown), m,
                             (jnp.array([0.3]), jnp.asarray(0.2)))
    s, _ = chem.solve(s, 1, tissue=t)
    s, _ = chem.solve(s, 2, tissue=t)
    assert eqx.debug.get_num_traces(counted) == 1


@pytest.mark.slow  # default tier under 10 min: moved here, run by make test-slow
def test_stiff_solver_selectable():
    """Strong diffusion on tiny cells: Tsit5 runs out of steps, Kvaerno5 solves it and agrees
    with the exact steady state."""
    t = grid(4, 1, size=1.0)
    m = Morphogen(D=(2000.0,), aux_breakdown=1.0, leaf_tip_source=1.0)
    for solver, ok in (("tsit5", False), ("kvaerno5", True)):
        chem = Chemistry(m, rd_dt=30.0, solver=solver, max_steps=256, rtol=1e-8, atol=1e-10)
        chem.initial_conditions(t, direction=(-1.0, 0.0))
        if not ok:
            with pytest.raises(ChemistryError, match="kvaerno5"):
                chem.solve(pack(t), 0, tissue=t)
        else:
            s, info = chem.solve(pack(t), 0, tissue=t)
            exact = _chain_system(t, 2000.0, 1.0, t.cell["source"])
            np.testing.assert_allclose(s.data.chem[:4, 0], exact, rtol=1e-6)
            assert info["ode_steps"] < 256


def test_from_params_and_registry():
    m = get_model("venation").from_params({"transport": 0.5, "D": [0.1, 0.0], "k1": 2})
    assert float(m.transport_rate) == 0.5 and float(m.k1) == 2.0
    assert "transport" in type(m).param_names()
    with pytest.raises(ValueError, match="'bogus'.*allowed: .*leaf_tip_source"):
        get_model("venation").from_params({"bogus": 1.0})
    with pytest.raises(ValueError, match="unknown model 'nope'.*morphogen"):
        get_model("nope")
    assert {"morphogen", "venation", "leaf_venation", "auxin_growth", "meinhardt",
            "turing"} <= set(MODELS)
    c = Chemistry.from_params(m, {"rd_dt": 5, "ode_accuracy": 1e-5, "solver": "dopri5"})
    assert c.rd_dt == 5.0 and c.cfg.rtol == 1e-5 and c.cfg.solver == "dopri5"
    with pytest.raises(ValueError, match="'T'"):
        Chemistry.from_params(m, {"T": 1.0})
    with pytest.raises(ValueError, match="unknown solver"):
        Chemistry(m, solver="rk4")


def test_growth_loop_chunks_equal_one_solve_meinhardt():
    """The growth loop restarts the solve every ``rd_dt``: 40 chunks of 5 time units must give the
    same state as one solve over 200 (on a static tissue, Meinhardt's nonlinear model from
    VirtualLeaf's file: restarting the solver every rd_dt changes nothing but rounding)."""

    scene = CONFIGS / "meinhardt.toml"
    out = []
    for rd_dt, steps in ((5.0, 40), (200.0, 1)):
        s = jaxleaf.load_scene(scene, **{"effects.enabled": ["chemistry"], "chemistry.rd_dt": rd_dt,
                                         "chemistry.rtol": 1e-9, "chemistry.atol": 1e-12,
                                         "run.steps": steps})
        out.append(jaxleaf.run(s, progress=False).tissue)
    a, b = out
    assert a.time == b.time == 200.0
    np.testing.assert_allclose(a.chem, b.chem, rtol=1e-6, atol=1e-9)
    # and something happened: the file's Y seed (cell 15) made A, which spread to every cell
    assert b.chem[15, 1] > 0.1 and np.median(b.chem[:, 1]) > 1e-3
