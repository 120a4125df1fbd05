"""The shipped models (jaxleaf.models): each reproduces its figure's mechanism on a small tissue."""


import jax.numpy as jnp
import numpy as np
import pytest
from helpers import CONFIGS, SHARED

import jaxleaf  # noqa: F401  (float64)
from jaxleaf import MechParams, grid, hex_tissue, pack
from jaxleaf.chemistry.solver import Chemistry, ChemistryError, make_context, rates
from jaxleaf.io.stats import cell_neighbours, inner_share, margin_depth, radial_positions
from jaxleaf.mechanics.simulate import MechanicsOptions, Simulation
from jaxleaf.mechanics.topology import divide_cell
from jaxleaf.models import AuxinGrowth, LeafVenation, Meinhardt, Morphogen, Turing, Venation
from jaxleaf.models._base import cell_centroids_host, margin_cells
from jaxleaf.tissue.tissue import WALL_SINK, WALL_SOURCE


# ---------------------------------------------------------------------- morphogen (Fig. 3)
def test_morphogen_three_zones_ordered_by_distance_from_source():
    """Steady gradient from the tip source: divide+expand near it, expand only further away,
    mature at the far end; housekeeping applies exactly that."""
    t = grid(8, 1, size=10.0)
    m = Morphogen(D=(0.5,), aux_breakdown=0.05, leaf_tip_source=1.0, theta1=1.0, theta2=0.05)
    chem = Chemistry(m, rd_dt=400.0)
    chem.initial_conditions(t, direction=(-1.0, 0.0))
    s, _ = chem.solve(pack(t), 0, tissue=t)
    src = int(np.argmax(t.cell["source"]))
    dist = np.linalg.norm(cell_centroids_host(t) - cell_centroids_host(t)[src], axis=1)
    zones = np.asarray(m.zones(s.data.chem))[: t.n_cells]
    order = np.argsort(dist)
    assert set(zones.tolist()) == {0, 1, 2}
    assert np.all(np.diff(zones[order]) <= 0), zones[order]  # 2 ... 1 ... 0 outward
    C = s.graph.cell_mask.shape[0]
    big = jnp.full(C, 3.0 * t.base_area)
    hk = m.housekeeping(s, big, jnp.asarray(t.base_area))
    n = t.n_cells
    np.testing.assert_array_equal(np.asarray(hk.divide[:n]), zones == 2)
    grew = np.asarray(hk.target_area[:n] - s.data.target_area[:n]) > 0
    np.testing.assert_array_equal(grew, zones >= 1)
    assert not np.any(np.asarray(hk.divide[n:]))


def test_morphogen_source_stays_with_the_margin_daughter():
    t = grid(3, 3, size=10.0)
    m = Morphogen()
    t.cell["source"] = np.zeros(t.n_cells)
    t.cell["source"][3] = 1.0  # middle of the left column: on the margin
    m.initial_conditions(t)
    assert t.cell["source"][3] == 1.0
    r = divide_cell(t, 3, 3.09017)
    assert r is not None
    assert t.cell["source"][r.daughter] == 1.0  # copied by divide_cell: two sources ...
    m.on_divide(t, [r])
    src = t.cell["source"]
    assert src.sum() == 1.0  # ... resolved to one
    margin = margin_cells(t)
    keeper = int(np.argmax(src))
    assert keeper in (r.parent, r.daughter) and margin[keeper]
    other = r.daughter if keeper == r.parent else r.parent
    assert not margin[other]  # the cut was vertical: the inner daughter lost the source


@pytest.mark.slow  # default tier under 10 min: moved here, run by make test-slow
def test_morphogen_growth_run_keeps_one_source_on_the_margin():
    t = hex_tissue(2, 2, radius=10.0)
    m = Morphogen(D=(0.05,), leaf_tip_source=0.2, aux_breakdown=0.01, theta1=0.05, theta2=0.01,
                  cell_expansion_rate=80.0)
    chem = Chemistry(m, rd_dt=5.0)
    chem.initial_conditions(t)
    sim = Simulation(t, params=MechParams(mc_stepsize=1.0),
                     mechanics=MechanicsOptions(criterion="fixed", max_sweeps=15),
                     housekeeping=chem.housekeeping, chemistry=chem, seed=0)
    sim.run(25)
    assert t.n_cells > 8
    src = t.cell["source"]
    assert src.sum() == 1.0 and margin_cells(t)[int(np.argmax(src))]
    c = t.chem[:, 0]
    assert int(np.argmax(c)) == int(np.argmax(src))  # the maximum sits at the source


# ---------------------------------------------------------------------- venation (Tutorials 4-5)
#: tutorial5_init.xml (VirtualLeaf2021 data/leaves, shared/virtualleaf-leaves/): the parameters
#: Tutorial 5 runs with, which Venation's defaults are
TUTORIAL5 = {"D": 1e-6, "k1": 1.0, "k2": 0.3, "r": 1.0, "kr": 1.0, "km": 1.0, "ka": 1.0,
             "transport": 0.36, "leaf_tip_source": 0.001, "aux_breakdown": 0.005,
             "initval": (0.0, 1.0), "cell_expansion_rate": 10.0, "rel_cell_div_threshold": 2.0}


def _wall_lengths(t):
    topo = t.topology
    d = t.pos[topo.he_next] - t.pos[topo.he_node]
    ln = np.hypot(d[:, 0], d[:, 1]) * (topo.he_side == 0)
    return np.bincount(topo.he_wall, ln, minlength=len(topo.wall_keys))


def _tutorial5_by_hand(t, p, sink=False):
    """Tutorial5::CellDynamics, WallDynamics, PINflux and CelltoCellTransport written out wall
    by wall as in tutorial5.cpp (VirtualLeaf's Mesh::Derivatives; the outside is the boundary
    polygon, auxin 0 and PIN 0). Returns (cell reactions, transport amounts per cell, membrane
    rates per wall): VirtualLeaf adds both cell parts without dividing by area. ``sink``: keep
    VirtualLeaf's transport terms of margin walls (the outside as a zero-auxin cell)."""
    L = _wall_lengths(t)
    C = t.n_cells
    react = np.zeros((C, 2))
    react[:, 0] = -p["aux_breakdown"] * t.chem[:, 0]
    amount = np.zeros((C, 2))
    dw = np.zeros((len(L), 2))

    def chem(i):
        return (0.0, 0.0) if i < 0 else tuple(t.chem[i])

    def pinflux(this, adj, p_atwall):
        adj_auxin = chem(adj)[0]
        receptor = adj_auxin * p["r"] / (p["kr"] + adj_auxin)
        pi = chem(this)[1]
        return p["k1"] * pi * receptor / (p["km"] + pi) - p["k2"] * p_atwall

    for w, k in enumerate(t.topology.wall_keys):
        c1, c2 = k[0], k[1]
        t1, t2 = t.wall_state[k][:, 0]
        dw[w] = pinflux(c1, c2, t1), (pinflux(c2, c1, t2) if c2 >= 0 else 0.0)
        for cell, rate in ((c1, dw[w, 0]), (c2, dw[w, 1])):
            if cell >= 0:  # dchem[1] = -SumFluxFromWalls(c, PINflux)
                amount[cell, 1] -= rate
        a1, a2 = chem(c1)[0], chem(c2)[0]
        phi = L[w] * p["D"] * (a2 - a1)
        trans12 = p["transport"] * t1 * a1 / (p["ka"] + a1)
        trans21 = p["transport"] * t2 * a2 / (p["ka"] + a2)
        d1, d2 = phi + trans21 - trans12, -phi + trans12 - trans21
        if c2 < 0 and not sink:
            d1 = 0.0  # jaxleaf's no-flux outside (the one documented difference)
        if t.wall_type.get(k) == WALL_SOURCE:
            d1 += p["leaf_tip_source"] * L[w]
            d2 += p["leaf_tip_source"] * L[w]
        amount[c1, 0] += d1
        if c2 >= 0:
            amount[c2, 0] += d2
    return react, amount, dw


def _tutorial_tissue(seed=0):
    """VirtualLeaf-sized 4-cell tissue (2x2 cells of 20 x 20) with two tip source walls and
    random auxin, cytosolic PIN and membrane PIN on every internal wall side."""
    t = grid(2, 2, size=20.0)
    m = Venation()
    m.initial_conditions(t)
    rng = np.random.default_rng(seed)
    t.chem[:] = rng.uniform(0.1, 3.0, (4, 2))
    for k in t.wall_state:
        t.wall_state[k][:] = rng.uniform(0.0, 2.0, (2, 1))
        if k[1] < 0:  # the boundary polygon's side holds nothing
            t.wall_state[k][1] = 0.0
    assert sum(v == WALL_SOURCE for v in t.wall_type.values()) == 2
    return t


@pytest.mark.parametrize("tutorial", [5, 4])
def test_venation_rhs_is_tutorial5_by_hand_on_four_cells(tutorial):
    """The right-hand side of ``venation`` equals Tutorial 5's equations evaluated by hand on a
    4-cell tissue (VirtualLeaf's convention: no division by area; and the physical one: the
    transport amounts divided by area), membranes included; Tutorial 4 is the same with
    ``aux_breakdown = 0``. Parameters are tutorial5_init.xml's (the model's defaults), with a
    faster D so that diffusion is visible next to active transport."""
    p = dict(TUTORIAL5, D=0.05)
    if tutorial == 4:
        p["aux_breakdown"] = 0.0
    m = Venation(D=(p["D"], 0.0), aux_breakdown=p["aux_breakdown"])
    t = _tutorial_tissue()
    s = pack(t)
    keys = t.topology.wall_keys
    wc = np.asarray(s.graph.wall_cells)[: len(keys)]
    C = s.graph.cell_mask.shape[0]
    assert [(int(a), int(b) if b < C else -1) for a, b in wc] == [k[:2] for k in keys]
    react, amount, dw = _tutorial5_by_hand(t, p)
    assert np.all(np.abs(amount) > 1e-6)  # every term is exercised
    dc, dwj = rates(m, s, convention="virtualleaf")
    np.testing.assert_allclose(np.asarray(dc)[:4], react + amount, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(np.asarray(dwj)[: len(keys), :, 0], dw, rtol=1e-12, atol=1e-15)
    dc, _ = rates(m, s, convention="physical")
    np.testing.assert_allclose(np.asarray(dc)[:4], react + amount / t.areas()[:, None],
                               rtol=1e-12, atol=1e-15)
    # VirtualLeaf's zero-auxin outside, opt-in
    react, amount, _ = _tutorial5_by_hand(t, p, sink=True)
    dc, _ = rates(Venation(D=(p["D"], 0.0), aux_breakdown=p["aux_breakdown"],
                           outside_sink=1.0), s, convention="virtualleaf")
    np.testing.assert_allclose(np.asarray(dc)[:4], react + amount, rtol=1e-12, atol=1e-15)


def test_venation_defaults_are_tutorial5_and_make_no_pin():
    """Defaults are tutorial5_init.xml's (read from the file where it is available); no PIN is
    produced or broken down: a closed tissue conserves cytosolic + membrane PIN exactly."""
    m = Venation()
    for k, v in TUTORIAL5.items():
        got = getattr(m, Venation.param_aliases.get(k, k))
        got = got[0] if k == "D" else got
        np.testing.assert_array_equal(np.asarray(got), np.asarray(v), err_msg=k)
    f = SHARED / "virtualleaf-leaves" / "tutorial5_init.xml"
    if f.is_file():
        _, par = jaxleaf.read_leafml(f, with_params=True)
        for k, v in TUTORIAL5.items():
            want = np.ravel(par[k])[: np.size(v)]
            np.testing.assert_allclose(np.ravel(v), want, err_msg=k)
    for extension in ("pin_prod", "pin_prod_in_epidermis", "pin_breakdown", "sam_efflux"):
        assert not hasattr(m, extension), extension
    t = _tutorial_tissue(1)
    for k in t.wall_type:
        t.wall_type[k] = 0  # closed: no source
    s = pack(t)
    dc, dw = rates(m, s, convention="virtualleaf")
    assert abs(float(np.sum(np.asarray(dc)[:4, 1]) + np.sum(np.asarray(dw)))) < 1e-14
    assert np.abs(np.asarray(dc)[:4, 1]).max() > 1e-3  # PIN does move


def test_venation_growth_and_division_are_tutorial5():
    """CellHouseKeeping: A_T += c / (1 + c) * cell_expansion_rate for every cell, divide past
    rel_cell_div_threshold * base_area; OnDivide: both daughters get initval[1] cytosolic PIN
    and an empty membrane on every wall (Tutorial 5), or keep it (Tutorial 4)."""
    t = _tutorial_tissue(2)
    m = Venation()
    s = pack(t)
    areas = jnp.asarray(np.r_[t.areas(), np.zeros(s.graph.cell_mask.shape[0] - 4)])
    areas = areas.at[1].set(2.01 * t.base_area)
    hk = m.housekeeping(s, areas, jnp.asarray(t.base_area))
    a = t.chem[:, 0]
    np.testing.assert_allclose(np.asarray(hk.target_area)[:4],
                               t.cell["target_area"] + a / (1 + a) * 10.0, rtol=1e-14)
    assert np.asarray(hk.divide)[:4].tolist() == [False, True, False, False]
    for reset in (1.0, 0.0):
        u = t.copy()
        r = divide_cell(u, 1, 3.09017, 0.05)
        assert r is not None
        before = {k: v.copy() for k, v in u.wall_state.items()}
        Venation(reset_membrane_pin=reset).on_divide(u, [r])
        assert u.chem[r.parent, 1] == u.chem[r.daughter, 1] == 1.0
        for k, v in u.wall_state.items():
            for side in (0, 1):
                mine = k[side] in (r.parent, r.daughter)
                want = 0.0 if (mine and reset) else before[k][side, 0]
                assert v[side, 0] == want, (k, side, reset)
        assert any(before[k][side, 0] > 0 for k in before for side in (0, 1)
                   if k[side] in (r.parent, r.daughter))


def test_venation_pin_faces_the_neighbour_with_most_auxin():
    """Up-the-gradient polarisation on a static patch fed at the tip: every cell that holds a
    meaningful amount of membrane PIN (at least 5 % of the largest cell's) has its most PIN-loaded
    membrane on the wall to its neighbour with the most auxin, and every membrane holds the
    quasi-steady amount of Tutorial 5's PINflux for its neighbour's auxin. This checks the
    polarisation rule, not a venation channel: on this patch auxin falls off smoothly from the
    tip (Fig. 4 itself: tests/scene/test_scenes_chemistry.py)."""
    t = hex_tissue(5, 7, radius=10.0)
    m = Venation(D=(0.1, 0.0), leaf_tip_source=0.01, aux_breakdown=1e-4)
    chem = Chemistry(m, rd_dt=1000.0)
    chem.initial_conditions(t, n_source_walls=2)
    s, _ = chem.solve(pack(t), 0, tissue=t)
    C = t.n_cells
    aux = np.asarray(s.data.chem[:C, 0])
    w = np.asarray(s.data.wall_chem[..., 0])
    sources = {k[0] for k, v in t.wall_type.items() if v == WALL_SOURCE}
    assert sources
    best, total = {}, np.zeros(C)
    for wi, (a, b, _) in enumerate(t.topology.wall_keys):
        for side, cell, nb in ((0, a, b), (1, b, a)):
            if cell < 0:
                continue
            total[cell] += w[wi, side]
            if cell not in best or w[wi, side] > best[cell][0]:
                best[cell] = (w[wi, side], nb)
    nbs = cell_neighbours(t)
    loaded = [c for c in range(C) if total[c] >= 0.05 * total.max()]
    assert len(loaded) >= 10  # PIN is not confined to the source cells (35 cells)
    for c in loaded:
        top = max(nbs[c], key=lambda j: aux[j])
        assert best[c][1] == top, (c, best[c], top)
    # Membrane turnover (k2 = 0.3) is fast against the auxin changes, so each membrane sits at
    # its quasi-steady state P_ij = k1 P_i R(c_j) / ((km + P_i) k2): within a cell P_ij / R(c_j)
    # is one number for all its walls (and margin membranes, R(0) = 0, are empty).
    pin = np.asarray(s.data.chem[:C, 1])
    ratio = {}
    for wi, (a, b, _) in enumerate(t.topology.wall_keys):
        for side, cell, nb in ((0, a, b), (1, b, a)):
            if cell < 0:
                continue
            if nb < 0:
                assert w[wi, side] < 1e-9 * total.max()
                continue
            r_nb = aux[nb] / (1.0 + aux[nb])
            ratio.setdefault(cell, []).append(w[wi, side] / r_nb)
    for c, rs in ratio.items():
        want = pin[c] / ((1.0 + pin[c]) * 0.3)
        np.testing.assert_allclose(rs, want, rtol=2e-2, err_msg=str(c))
    # auxin has left the source cells in meaningful amounts
    outside = [c for c in range(C) if c not in sources]
    assert max(aux[c] for c in outside) > 0.05 * aux.max()


# ---------------------------------------------------------------------- leaf venation (Fig. 4)
def _closed_leaf_venation(**kw):
    """A closed hex patch (no source or sink walls) with random auxin, PIN and AUX1."""
    t = hex_tissue(4, 5, radius=10.0)
    m = LeafVenation(leaf_tip_source=0.0, pin_prod=0.0, pin_prod_in_epidermis=0.0,
                     pin_breakdown=0.0, aux1prod=0.0, aux1decay=0.0, **kw)
    m.initial_conditions(t)
    for k, v in list(t.wall_type.items()):
        t.wall_type[k] = 0
    rng = np.random.default_rng(3)
    t.chem[:, 0] = rng.uniform(0.5, 2.0, t.n_cells)
    t.chem[:, 1] = rng.uniform(0.5, 1.5, t.n_cells)
    t.chem[:, 2] = rng.uniform(0.0, 1.0, t.n_cells)
    return t, m


def test_leaf_venation_conserves_auxin_and_pin_in_a_closed_patch():
    """No sources, sinks, production or decay: auxin (diffusion, PIN export, AUX1 import all
    move it between cells) and PIN (membranes + cytosol) are conserved to solver tolerance, in
    the physical convention (amounts = concentration x area)."""
    t, m = _closed_leaf_venation(k1=0.05, k2=1e-3, transport_rate=0.5,
                                   aux1transport=0.3)
    chem = Chemistry(m, rd_dt=200.0, rtol=1e-10, atol=1e-13)
    chem.bind(t)
    s0 = pack(t)
    s1, info = chem.solve(s0, 0, tissue=t)
    assert info["ode_steps"] > 0
    C, a = t.n_cells, t.areas()

    def amounts(s):
        c = np.asarray(s.data.chem[:C])
        return (float(np.sum(c[:, 0] * a)),
                float(np.sum(c[:, 1] * a) + np.sum(np.asarray(s.data.wall_chem[..., 0]))))

    aux0, pin0 = amounts(s0)
    aux1, pin1 = amounts(s1)
    assert float(np.sum(s1.data.wall_chem)) > 10.0  # PIN did move to the membranes (measured 47)
    assert np.ptp(np.asarray(s1.data.chem[:C, 0]) - t.chem[:, 0]) > 1e-2  # auxin did move
    assert aux1 == pytest.approx(aux0, rel=1e-9) and pin1 == pytest.approx(pin0, rel=1e-9)


def test_leaf_venation_aux1_pulls_auxin_into_the_importing_cell():
    """AUX1 import alone (no PIN, no diffusion): at uniform auxin, the one cell with AUX1 gains
    exactly what its neighbours lose, at ``aux1transport * X * a / (kaux1 + a)`` per wall."""
    t = hex_tissue(3, 3, radius=10.0)
    m = LeafVenation(D=(0.0, 0.0, 0.0, 0.0), k1=0.0, aux1transport=0.2, kaux1=1.0,
                     leaf_tip_source=0.0)
    m.initial_conditions(t)
    t.chem[:, 0] = 1.0
    t.chem[:, 2] = 0.0
    t.chem[4, 2] = 2.0  # the middle cell imports
    r = np.asarray(rates(m, pack(t), convention="virtualleaf")[0])[: t.n_cells, 0]
    nbs = cell_neighbours(t)[4]
    assert r[4] == pytest.approx(len(nbs) * 0.2 * 2.0 * 0.5)
    assert all(r[j] == pytest.approx(-0.2 * 2.0 * 0.5) for j in nbs)
    assert r.sum() == pytest.approx(0.0, abs=1e-12)


def test_leaf_venation_van3_is_a_bistable_switch():
    """``dV/dt = van3prod a - van3autokat V + V^2 / (1 + van3sat V^2)``: without auxin, 0 and
    V* = (1 + sqrt(0.6)) / 2 ~ 0.887 are stable (0.113 unstable), so a cell the peak switched on
    stays on; enough auxin (a = 50) switches any cell on."""
    m = LeafVenation()
    t = hex_tissue(1, 1, radius=10.0)
    m.initial_conditions(t)
    s = pack(t)
    cell = make_context(m, s).cell

    def dv(v, a):
        c = jnp.zeros((s.graph.cell_mask.shape[0], 4)).at[:, 0].set(a).at[:, 3].set(v)
        return float(m.cell_dynamics(c, cell)[0, 3])

    v_hi, v_lo = (1 + np.sqrt(0.6)) / 2, (1 - np.sqrt(0.6)) / 2
    assert dv(v_hi, 0.0) == pytest.approx(0.0, abs=1e-12)
    assert dv(v_lo, 0.0) == pytest.approx(0.0, abs=1e-12)
    assert dv(0.05, 0.0) < 0 < dv(0.5, 0.0) and dv(1.2, 0.0) < 0
    assert all(dv(v, 50.0) > 0 for v in np.linspace(0.0, 0.85, 50))


def test_leaf_venation_sink_walls_draw_pin_and_drain_auxin():
    """On an aux_sink wall the outside counts as holding ``sam_auxin``: the cell inserts PIN in
    that membrane (other margin membranes get none) and loses auxin through it."""
    t = hex_tissue(3, 3, radius=10.0)
    m = LeafVenation(k1=0.05, sam_efflux=0.1)
    m.initial_conditions(t, n_source_walls=0, sink_walls=1)
    sink = [k for k, v in t.wall_type.items() if v == WALL_SINK]
    assert len(sink) == 1
    t.chem[:, 0] = 1.0
    t.chem[:, 1] = 1.0
    chem = Chemistry(m, rd_dt=100.0, convention="virtualleaf")
    s1, ok = chem.solve(pack(t), 0, tissue=t)
    assert bool(ok)
    w = np.asarray(s1.data.wall_chem[..., 0])
    keys = t.topology.wall_keys
    margin = [i for i, k in enumerate(keys) if k[1] == -1]
    i_sink = keys.index(sink[0])
    assert w[i_sink, 0] > 1e-3 and all(w[i, 0] == 0.0 for i in margin if i != i_sink)
    c = sink[0][0]
    assert float(s1.data.chem[c, 0]) < 1.0


# ---------------------------------------------------------------------- auxin growth (Fig. 5)
FIG5_LEAF = CONFIGS / "leaves" / "auxin_growth.xml.gz"
#: the Fig. 5 model as in configs/fig5_auxin_growth.toml (VirtualLeaf's AuxinGrowth parameters,
#: VirtualLeaf convention; leaf_tip_source raised, auxin shared at division)
FIG5_MODEL = {"leaf_tip_source": 5e-4, "transport": 0.36, "D": [1e-6, 0.0],
              "aux_breakdown": 1e-4, "cell_expansion_rate": 10.0, "rel_cell_div_threshold": 2.0,
              "division_reset": 2.0}


def _fig5_history(max_cells, seed=1, model=None):
    """Grow VirtualLeaf's 4-cell auxin_growth.xml with the Fig. 5 model to ``max_cells``.

    Per step: cell count, auxin, margin flags, graph depth from the margin (0 = margin cell), the
    distance of each centroid from the area-weighted tissue centre over the mean margin-cell
    distance (``rn``), areas, and each cell's founder (the cell it descends from at the first
    step with >= 20 cells, -1 before)."""
    scene = jaxleaf.load_scene({
        "tissue": {"leafml": str(FIG5_LEAF)},
        "effects": {"enabled": ["area", "wall_springs", "growth", "division", "yielding",
                                "chemistry"]},
        "mechanics": {"lambda_length": 100.0, "T": 1.0, "mc_stepsize": 0.4,
                      "energy_threshold": 1000.0, "rel_perimeter_stiffness": 2.0},
        "topology": {"yielding_threshold": 4.0},
        "growth": {"rule": "model"},
        "chemistry": {"model": "auxin_growth", "rd_dt": 10.0, "initial_conditions": True,
                      "convention": "virtualleaf"},
        "model": dict(FIG5_MODEL, **(model or {})),
        "run": {"seed": seed},
    })
    sim = scene.simulation()
    founder = []
    inner = sim.chemistry.on_divide

    def on_divide(t, divisions):
        for d in divisions:
            if founder:
                founder.extend([-1] * (d.daughter + 1 - len(founder)))
                founder[d.daughter] = founder[d.parent]
        inner(t, divisions)

    sim.chemistry.on_divide = on_divide
    hist = []

    def record(s, rec):
        t = s.tissue
        if not founder and t.n_cells >= 20:
            founder.extend(range(t.n_cells))
        nb = cell_neighbours(t)
        margin = margin_cells(t)
        hist.append(dict(n=t.n_cells, c=t.chem[:, 0].copy(), margin=margin,
                         depth=margin_depth(nb, margin), rn=radial_positions(t, margin),
                         area=t.areas(), nb=nb,
                         founder=np.array(founder if founder else [-1] * t.n_cells)))

    sim.run(3000, max_cells=max_cells, callback=record)
    return hist, sim.tissue


def _inner_enrichment(h):
    """Auxin share of the cells within half the tissue radius over their share of the cells."""
    return inner_share(h["c"], h["rn"])


def _clone_growth_vs_auxin(hist):
    """From the first step with >= 20 cells to the end: each founder's area growth (its
    descendants' total area at the end over its area then) and its time-mean growth signal
    c / (1 + c) (over its descendants, area-weighted); returns (growth, signal) per founder."""
    first = next(k for k, h in enumerate(hist) if h["n"] >= 20)
    n0 = hist[first]["n"]
    sig = np.zeros(n0)
    for h in hist[first:]:
        f, w = h["founder"], h["area"] * h["c"] / (1 + h["c"])
        sig += np.bincount(f, w, n0) / np.bincount(f, h["area"], n0)
    sig /= len(hist) - first
    end = hist[-1]
    growth = np.bincount(end["founder"], end["area"], n0) / hist[first]["area"]
    return growth, sig


@pytest.mark.parametrize("mode", [0, 1, 2])
def test_auxin_growth_initial_pin_stock_and_division_modes(mode):
    """A PIN stock ``pin_initval`` per cell, perimeter source walls; at division (0) daughters
    keep the parent's concentrations, (1) VirtualLeaf as shipped: auxin 0 and a fresh PIN stock,
    (2) auxin shared by area (amount conserved) and a fresh PIN stock."""
    t = hex_tissue(2, 2, radius=10.0)
    m = AuxinGrowth(division_reset=float(mode), pin_initval=0.7)
    m.initial_conditions(t)
    assert np.all(t.chem[:, 0] == 0) and np.all(t.chem[:, 1] == 0.7)
    assert all(t.wall_type[k] == WALL_SOURCE for k in t.topology.wall_keys if k[1] == -1)
    t.chem[:, 0], t.chem[:, 1] = 2.0, 0.3
    a0 = t.areas()[0]
    r = divide_cell(t, 0, 3.09017)
    assert r is not None
    m.on_divide(t, [r])
    a = t.areas()[[r.parent, r.daughter]]
    aux, pin = t.chem[[r.parent, r.daughter], 0], t.chem[[r.parent, r.daughter], 1]
    expect = {0: ([2.0, 2.0], [0.3, 0.3]), 1: ([0.0, 0.0], [0.7, 0.7]),
              2: (2.0 * a / a.sum(), [0.7, 0.7])}[mode]
    np.testing.assert_allclose(aux, expect[0], rtol=1e-12)
    np.testing.assert_allclose(pin, expect[1], rtol=1e-12)
    assert a.sum() == pytest.approx(a0, rel=1e-9)
    assert np.all(t.chem[1:r.daughter, 0] == 2.0)  # the other cells are untouched


@pytest.mark.slow  # default tier under 10 min: moved here, run by make test-slow
def test_auxin_growth_early_central_maximum_and_auxin_driven_growth():
    """Fig. 5, the small cluster (seed 1): auxin accumulates in its centre (the inner cells hold
    more than 1.5x their share; measured 1.58) and cells grow where auxin is. Which cell holds
    the single maximum, and how strong the central phase is, depend on the seed: the shipped
    scene over five seeds is tests/scene/test_scenes_chemistry.py's slow test."""
    hist, t = _fig5_history(40)
    # every margin wall, also those made by divisions, is a source wall
    assert all(t.wall_type.get(k) == WALL_SOURCE for k in t.topology.wall_keys if k[1] == -1)
    assert hist[-1]["n"] >= 40 and all(np.isfinite(h["c"]).all() for h in hist)
    early = [h for h in hist if 8 < h["n"] <= 20 and (~h["margin"]).any()]
    assert len(early) >= 10
    assert np.nanmean([_inner_enrichment(h) for h in early]) > 1.5
    growth, sig = _clone_growth_vs_auxin(hist)
    q = np.argsort(sig)
    k = len(q) // 4
    assert growth[q[-k:]].mean() > 1.3 * growth[q[:k]].mean(), (growth[q], sig[q])
    assert np.corrcoef(sig, growth)[0, 1] > 0.5


@pytest.mark.slow
def test_auxin_growth_later_maxima_at_the_perimeter():
    """Fig. 5, later (seed 1, to 150 cells): the tissue is several cells deep, the auxin maximum
    has moved to the outer half, and growth follows auxin (clones with more auxin grow more).
    VirtualLeaf's own runs with these settings (benchmarks/results/vl_fig5.jsonl) all end with
    the maximum in the outer half and 4-5 cells deep. How early the centre drains depends on the
    seed, in VirtualLeaf too: tests/scene/test_scenes_chemistry.py checks the late phase over seeds
    against VirtualLeaf's runs (here, seed 1 keeps its maximum in the centre until ~110 cells
    and its inner cells still hold 0.8x their share at 150)."""
    hist, t = _fig5_history(150)
    late = [h for h in hist if h["n"] >= 90]
    assert late and max(h["depth"].max() for h in late) >= 3
    end = hist[-1]
    assert end["rn"][np.argmax(end["c"])] > 0.5
    growth, sig = _clone_growth_vs_auxin(hist)
    assert np.corrcoef(sig, growth)[0, 1] > 0.5


# ---------------------------------------------------------------------- Meinhardt
def test_meinhardt_margin_is_a_sink_for_A_only():
    t = hex_tissue(3, 3, radius=10.0)
    m = Meinhardt()
    m.initial_conditions(t, seed=0)
    s = pack(t)
    dc, _ = rates(m, s)
    class Closed(Meinhardt):
        def boundary_flux(self, c1, w, wall):
            return jnp.zeros_like(c1)

    dc0, _ = rates(Closed(), s)
    diff = np.asarray(dc - dc0)[: t.n_cells]
    margin = margin_cells(t)
    assert np.all(diff[:, [0, 2, 3]] == 0)
    assert np.all(diff[margin, 1] < 0) and np.all(diff[~margin, 1] == 0)
    # exact: -D_A * A * (margin length) / area
    topo = t.topology
    d = t.pos[topo.he_next] - t.pos[topo.he_node]
    ln = np.hypot(d[:, 0], d[:, 1]) * (topo.he_twin < 0)
    mlen = np.bincount(topo.he_cell, ln, minlength=t.n_cells)
    np.testing.assert_allclose(diff[:, 1], -0.002 * t.chem[:, 1] * mlen / t.areas(), rtol=1e-10)


@pytest.mark.slow  # 50-72 s under load; the mechanism is tested in the default tier
def test_meinhardt_grows_with_finite_non_negative_chemistry():
    t = hex_tissue(3, 3, radius=10.0)
    m = Meinhardt(cell_expansion_rate=60.0, constituous_expansion_limit=12.0)
    chem = Chemistry(m, rd_dt=5.0)
    chem.initial_conditions(t, seed=1)
    sim = Simulation(t, params=MechParams(mc_stepsize=1.0),
                     mechanics=MechanicsOptions(criterion="fixed", max_sweeps=10),
                     housekeeping=chem.housekeeping, chemistry=chem, seed=0)
    recs = sim.run(15)
    assert sum(r["divisions"] for r in recs) > 0
    assert np.all(np.isfinite(t.chem)) and np.min(t.chem) >= 0
    assert t.chem_names == ("Y", "A", "H", "S")


def test_meinhardt_reaction_rates_are_virtualleafs_and_H_zero_is_an_error():
    """MeinhardtPlugin::CellDynamics by hand on a closed (D = 0) 4-cell tissue, and a live cell
    with H = 0 makes the solve fail naming the step and the cell (no zero rate)."""
    t = grid(2, 2, size=10.0)
    m = Meinhardt(D=(0.0, 0.0, 0.0, 0.0))
    m.initial_conditions(t)
    rng = np.random.default_rng(4)
    t.chem[:] = rng.uniform(0.1, 2.0, (4, 4))
    dc, _ = rates(m, pack(t))
    Y, A, H, S = t.chem.T
    want = np.stack([0.002 * A - 0.1 * Y + Y**2 / (1 + 10 * Y**2),
                     0.004 * A**2 * S / H - 0.12 * A + 0.03 * Y,
                     0.004 * A**2 * S - 0.04 * H + 3e-4 * Y,
                     0.02 - 0.02 * S - 0.4 * Y * S], axis=1)
    np.testing.assert_allclose(np.asarray(dc)[:4], want, rtol=1e-13)
    t.chem[2, 2] = 0.0
    chem = Chemistry(m, rd_dt=5.0)
    chem.bind(t)
    with pytest.raises(ChemistryError) as ei:
        chem.solve(pack(t), step=5, tissue=t)
    msg = str(ei.value)
    assert "step 5" in msg and "non-finite" in msg and "cells [2]" in msg



def test_meinhardt_rhs_in_virtualleafs_convention_by_hand():
    """The whole right-hand side on a 3x3 hex tissue with random values, against the plugin's
    C++ by hand (MeinhardtPlugin::CellDynamics + CelltoCellTransport, mesh.cpp Derivatives): per
    wall element of length l between cells i and j, dc_i += l * D * (c_j - c_i); on the margin
    only dA_i -= l * D[1] * A_i; nothing divided by area."""
    t = hex_tissue(3, 3, radius=10.0)
    m = Meinhardt()
    m.initial_conditions(t)
    rng = np.random.default_rng(7)
    t.chem[:] = rng.uniform(0.1, 2.0, t.chem.shape)
    dc, _ = rates(m, pack(t), convention="virtualleaf")
    Y, A, H, S = t.chem.T
    want = np.stack([0.002 * A - 0.1 * Y + Y**2 / (1 + 10 * Y**2),
                     0.004 * A**2 * S / H - 0.12 * A + 0.03 * Y,
                     0.004 * A**2 * S - 0.04 * H + 3e-4 * Y,
                     0.02 - 0.02 * S - 0.4 * Y * S], axis=1)
    D = np.array([0.0, 0.002, 0.018, 0.02])
    topo = t.topology
    d = t.pos[topo.he_next] - t.pos[topo.he_node]
    for h, (i, length) in enumerate(zip(topo.he_cell, np.hypot(d[:, 0], d[:, 1]))):
        j = topo.he_twin[h]
        if j < 0:
            want[i, 1] -= length * D[1] * A[i]
        else:
            want[i] += length * D * (t.chem[topo.he_cell[j]] - t.chem[i])
    assert (topo.he_twin < 0).any() and (topo.he_twin >= 0).any()
    np.testing.assert_allclose(np.asarray(dc)[: t.n_cells], want, rtol=1e-12, atol=1e-15)


def _meinhardt_file_course(convention, t_end=1000.0, dt=10.0, homogeneous=False):
    """A, Y every ``dt`` on VirtualLeaf's static 16-cell meinhardt_init.xml tissue."""
    from jaxleaf.chemistry.solver import integrate
    from jaxleaf.io.leafml import name_chemicals, read_leafml

    t = read_leafml(CONFIGS / "leaves"
                    / "meinhardt_init.xml.gz")
    m = Meinhardt()
    if homogeneous:
        m.initial_conditions(t, seed=1)
    else:
        name_chemicals(t, m.cell_chemicals, m.wall_chemicals)
    s = pack(t)
    chem, out = s.data.chem, []
    for k in range(int(t_end / dt)):
        sol = integrate(m, s, (k + 1) * dt, t0=k * dt, chem=chem, convention=convention,
                        rtol=1e-6, atol=1e-12)
        assert bool(sol.ok)
        chem = sol.chem
        out.append(np.asarray(chem[: t.n_cells]))
    return t, np.array(out)  # (steps, cells, 4)


def test_meinhardt_activator_does_not_collapse_from_virtualleafs_file():
    """VirtualLeaf's experiment (the file's values: Y = 1 in margin cell 15 only, A = 0,
    H = 7e-215) on its static 16 cells for t = 0..1000: the seed's rho0 Y keeps making A, which
    pulses there (VirtualLeaf, run on this machine kind: between ~0.2 and ~2.8) and spreads to
    every other cell (VirtualLeaf: median 0.004-0.05). The two ways jaxleaf's old scene lost it,
    each alone: the homogeneous start without the Y seed (A = 0 is stable: it collapses), and
    the physical convention (flux / area: ~270x slower diffusion, A stays in the seed cell)."""
    t, c = _meinhardt_file_course("virtualleaf")
    A, Y = c[:, :, 1], c[:, :, 0]
    seed = int(np.argmax(t.chem[:, 0]))
    assert seed == 15 and margin_cells(t)[seed]
    late = A[10:, seed]  # after t = 100
    assert late.max() > 2.0 and late.min() > 0.1  # pulses, never collapses
    peaks = [k for k in range(1, len(late) - 1) if late[k - 1] < late[k] >= late[k + 1]
             and late[k] > 1.0]
    assert 9 <= len(peaks) <= 11  # a pulse every ~85 (VirtualLeaf's reference: ~175, unexplained)
    others = np.delete(A, seed, axis=1)
    assert np.median(others[10:], axis=1).min() > 1e-3
    assert 0.85 < Y[-1, seed] < 0.95 and np.delete(Y[-1], seed).max() < 0.5
    # without the seed: collapse
    _, h = _meinhardt_file_course("virtualleaf", dt=1000.0, homogeneous=True)
    assert h[-1, :, 1].max() < 1e-10
    # physical convention: the seed stays on, the others see almost nothing
    _, p = _meinhardt_file_course("physical", dt=1000.0)
    assert p[-1, seed, 1] > 0.1 and np.median(np.delete(p[-1, :, 1], seed)) < 1e-5


def test_meinhardt_growth_switch_is_virtualleafs():
    """CellHouseKeeping: below constituous_expansion_limit every cell grows by the rate; then
    max(0, (1 - vessel_inh_level S) rate) for Y < 0.5 and vessel_expansion_rate for Y >= 0.5; a
    limit of 0 means constant growth always (``!par->constituous_expansion_limit``)."""
    t = grid(2, 2, size=10.0)
    t.chem = np.array([[0.0, 0, 1, 0.4], [0.0, 0, 1, 1.3], [0.7, 0, 1, 0.2], [0.49, 0, 1, 0.9]])
    t.chem_names = Meinhardt.cell_chemicals
    s = pack(t)
    a = jnp.zeros(s.graph.cell_mask.shape[0])
    for limit, want in ((4.0, [0.6, 0.0, 0.25, 0.1]), (5.0, [1.0] * 4), (0.0, [1.0] * 4)):
        m = Meinhardt(constituous_expansion_limit=limit)
        hk = m.housekeeping(s, a, jnp.asarray(t.base_area))
        np.testing.assert_allclose(np.asarray(hk.target_area - s.data.target_area)[:4], want,
                                   rtol=1e-12)
    assert np.asarray(hk.cell_type)[:4].tolist() == [0, 0, 1, 0]


def test_vessel_pattern_tells_lines_from_a_cluster():
    """The measure the slow growth test uses: a compact cluster and a line of vessel cells."""
    from jaxleaf.models.meinhardt import vessel_pattern

    t = hex_tissue(9, 9, radius=5.0)
    cen = cell_centroids_host(t)
    mid = cen.mean(axis=0)
    r = np.linalg.norm(cen - mid, axis=1)
    t.chem = np.zeros((t.n_cells, 4))
    t.chem[np.argsort(r)[:40], 0] = 0.9  # a round cluster of 40 cells
    blob = vessel_pattern(t)
    assert blob["vessels"] == 40 and blob["components"] == [40]
    assert blob["interior"] > 0.3 and blob["diameter"] <= 2 * np.sqrt(40) and blob["tips"] == 0
    t.chem[:, 0] = 0.0
    row = np.nonzero(np.abs(cen[:, 1] - cen[np.argmin(r), 1]) < 1.0)[0]
    t.chem[row, 0] = 0.9  # one row of cells
    line = vessel_pattern(t)
    assert line["components"] == [len(row)] and line["interior"] == 0.0
    assert line["diameter"] == len(row) - 1 and line["tips"] == 2



@pytest.mark.slow
def test_meinhardt_scene_grows_a_branching_vessel_network():
    """configs/meinhardt.toml, VirtualLeaf's experiment, to t = 16500 (VirtualLeaf, run on this
    machine kind with rseed 1: ~440 cells, a branching network of vessel cells one or two cells
    wide growing out of the seed, only the seed a vessel cell on the margin). Lines, not a
    blob: one connected network, almost no vessel cell surrounded by vessel cells (a round
    cluster: > 30 %), a longest path well above a cluster's (~1.1 sqrt(n)), at least 3 tips."""
    import warnings

    from jaxleaf.models.meinhardt import vessel_pattern

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # VirtualLeaf parameters of the leaf file
        scene = jaxleaf.load_scene(CONFIGS
                                   / "meinhardt.toml")
    t = jaxleaf.run(scene, out=None, progress=False).tissue
    assert t.time == 16500.0 and 300 <= t.n_cells <= 800
    p = vessel_pattern(t)
    n = p["components"][0]
    assert p["vessels"] >= 40 and n >= 0.9 * p["vessels"], p
    assert p["interior"] <= 0.1 and p["diameter"] >= 2.5 * np.sqrt(n) and p["tips"] >= 3, p
    Y = t.chem[:, 0]
    assert np.sum(margin_cells(t) & (Y >= 0.5)) <= 3
    assert np.mean((Y > 0.2) & (Y < 0.5)) < 0.02  # Y is bimodal


# ---------------------------------------------------------------------- Turing
def test_turing_pattern_forms_from_a_small_perturbation():
    t = grid(10, 10, size=10.0)
    m = Turing()
    chem = Chemistry(m, rd_dt=500.0, max_steps=8192)
    chem.initial_conditions(t, seed=0)
    A0 = t.chem[:, 0].copy()
    cv0 = A0.std() / A0.mean()
    assert 0 < cv0 < 0.01
    s, _ = chem.solve(pack(t), 0, tissue=t)
    A = np.asarray(s.data.chem[: t.n_cells, 0])
    assert A.std() / A.mean() > 100 * cv0
    nb = cell_neighbours(t)
    peaks = [i for i in range(t.n_cells) if all(A[i] > A[j] for j in nb[i])]
    assert len(peaks) >= 3  # spots, not one blob
    assert np.all(A > 0)
