"""The shipped models (jaxleaf.models): each reproduces its figure's mechanism on a small tissue."""

import jax.numpy as jnp
import numpy as np
import pytest

import jaxleaf  # noqa: F401  (float64)
from jaxleaf import MechParams, grid, hex_tissue, pack
from jaxleaf._chemistry import Chemistry, rates
from jaxleaf._simulate import MechanicsOptions, Simulation, TopologyOptions
from jaxleaf._tissue import WALL_SOURCE
from jaxleaf._topology import divide_cell
from jaxleaf.models import AuxinGrowth, Meinhardt, Morphogen, Turing, Venation
from jaxleaf.models._base import cell_centroids_host, margin_cells


def _neighbours(t):
    nb = {i: set() for i in range(t.n_cells)}
    for a, b, _ in t.topology.wall_keys:
        if b >= 0:
            nb[a].add(b)
            nb[b].add(a)
    return nb


# ---------------------------------------------------------------------- morphogen (Fig. 3)
def test_morphogen_three_zones_ordered_by_distance_from_source():
    """Steady gradient from the tip source: divide+expand near it, expand only further away,
    mature at the far end; housekeeping applies exactly that."""
    t = grid(8, 1, size=10.0)
    m = Morphogen(D=(0.5,), aux_breakdown=0.05, leaf_tip_source=1.0, theta1=1.0, theta2=0.05)
    chem = Chemistry(m, rd_dt=400.0)
    chem.initial_conditions(t, direction=(-1.0, 0.0))
    s, _ = chem.solve(pack(t), 0)
    src = int(np.argmax(t.cell["source"]))
    dist = np.linalg.norm(cell_centroids_host(t) - cell_centroids_host(t)[src], axis=1)
    zones = np.asarray(m.zones(s.chem))[: t.n_cells]
    order = np.argsort(dist)
    assert set(zones.tolist()) == {0, 1, 2}
    assert np.all(np.diff(zones[order]) <= 0), zones[order]  # 2 ... 1 ... 0 outward
    C = s.cell_mask.shape[0]
    big = jnp.full(C, 3.0 * t.base_area)
    hk = m.housekeeping(s, big, jnp.asarray(t.base_area))
    n = t.n_cells
    np.testing.assert_array_equal(np.asarray(hk.divide[:n]), zones == 2)
    grew = np.asarray(hk.target_area[:n] - s.target_area[:n]) > 0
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


# ---------------------------------------------------------------------- venation (Fig. 4)
def test_venation_pin_faces_the_neighbour_with_most_auxin():
    """Up-the-gradient polarisation on a static patch fed at the tip: every cell that holds a
    meaningful amount of membrane PIN (at least 5 % of the largest cell's) has its most PIN-loaded
    membrane on the wall to its neighbour with the most auxin, and that membrane carries a clear
    share of the cell's PIN. This checks the polarisation rule, not a venation channel: on this
    patch auxin falls off smoothly from the tip (Fig. 4 itself: tests/test_scenes_chemistry.py)."""
    t = hex_tissue(5, 7, radius=10.0)
    m = Venation(D=(0.1, 0.0), leaf_tip_source=0.01, aux_breakdown=1e-4)
    chem = Chemistry(m, rd_dt=1000.0)
    chem.initial_conditions(t, n_source_walls=2)
    s, _ = chem.solve(pack(t), 0)
    C = t.n_cells
    aux = np.asarray(s.chem[:C, 0])
    w = np.asarray(s.wall_chem[..., 0])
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
    nbs = _neighbours(t)
    loaded = [c for c in range(C) if total[c] >= 0.05 * total.max()]
    assert len(loaded) >= 10  # PIN is not confined to the source cells (35 cells)
    for c in loaded:
        top = max(nbs[c], key=lambda j: aux[j])
        assert best[c][1] == top, (c, best[c], top)
        assert best[c][0] > 0.25 * total[c]  # polarised (6 walls: 1/6 each if not)
    # auxin has left the source cells in meaningful amounts
    outside = [c for c in range(C) if c not in sources]
    assert max(aux[c] for c in outside) > 0.05 * aux.max()


# ---------------------------------------------------------------------- auxin growth (Fig. 5)
@pytest.mark.slow
def test_auxin_growth_maxima_and_localised_growth_long():
    _auxin_growth_run(steps=90)


def test_auxin_growth_maxima_and_localised_growth():
    _auxin_growth_run(steps=55)


def _auxin_growth_run(steps):
    t = hex_tissue(4, 4, radius=10.0)
    m = AuxinGrowth.from_params({"leaf_tip_source": 1e-2, "transport": 0.36, "D": [1e-3, 0.0],
                                 "cell_expansion_rate": 50.0})
    chem = Chemistry(m, rd_dt=10.0)
    chem.initial_conditions(t)
    assert all(t.wall_type[k] == WALL_SOURCE for k in t.topology.wall_keys if k[1] == -1)
    sim = Simulation(t, params=MechParams(), mechanics=MechanicsOptions(criterion="fixed",
                                                                       max_sweeps=10),
                     housekeeping=chem.housekeeping, chemistry=chem, seed=1)
    ta0 = t.cell["target_area"].copy()
    sim.run(steps)
    assert t.n_cells > 16  # it grew and divided
    c = t.chem[:, 0]
    nb = _neighbours(t)
    maxima = [i for i in range(t.n_cells) if all(c[i] > c[j] for j in nb[i])]
    assert maxima and max(c[maxima]) > 1.3 * np.median(c)
    assert np.min(c) < 0.2 * np.max(c)  # PIN drained the interior: a real pattern
    # Growth concentrates at high auxin: the top quarter is bigger than the bottom quarter.
    a = t.areas()
    q = np.argsort(c)
    k = max(2, t.n_cells // 4)
    assert a[q[-k:]].mean() > 1.1 * a[q[:k]].mean()
    assert t.cell["target_area"][: len(ta0)].sum() > ta0.sum()
    # margin walls created by divisions stayed source walls
    assert all(t.wall_type.get(k) == WALL_SOURCE for k in t.topology.wall_keys if k[1] == -1)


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


def test_meinhardt_grows_with_finite_non_negative_chemistry():
    t = hex_tissue(3, 3, radius=10.0)
    m = Meinhardt(cell_expansion_rate=60.0, growth_switch_cells=12.0)
    chem = Chemistry(m, rd_dt=5.0)
    chem.initial_conditions(t, seed=1)
    sim = Simulation(t, params=MechParams(mc_stepsize=1.0),
                     mechanics=MechanicsOptions(criterion="fixed", max_sweeps=10),
                     housekeeping=chem.housekeeping, chemistry=chem, seed=0)
    recs = sim.run(15)
    assert sum(r["divisions"] for r in recs) > 0
    assert np.all(np.isfinite(t.chem)) and np.min(t.chem) >= 0
    assert t.chem_names == ("Y", "A", "H", "S")


# ---------------------------------------------------------------------- Turing
def test_turing_pattern_forms_from_a_small_perturbation():
    t = grid(10, 10, size=10.0)
    m = Turing()
    chem = Chemistry(m, rd_dt=500.0, max_steps=8192)
    chem.initial_conditions(t, seed=0)
    A0 = t.chem[:, 0].copy()
    cv0 = A0.std() / A0.mean()
    assert 0 < cv0 < 0.01
    s, _ = chem.solve(pack(t), 0)
    A = np.asarray(s.chem[: t.n_cells, 0])
    assert A.std() / A.mean() > 100 * cv0
    nb = _neighbours(t)
    peaks = [i for i in range(t.n_cells) if all(A[i] > A[j] for j in nb[i])]
    assert len(peaks) >= 3  # spots, not one blob
    assert np.all(A > 0)
