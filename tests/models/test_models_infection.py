"""VirtualLeaf2021's Infection plugin (src/Models/Infection/Infection.cpp; jaxleaf.models.infection)
against its C++ rules written out by hand, what it is for (the pathogen spreads from the fungus
to its neighbours and weakens their walls), the host hook after housekeeping in single runs and
batches, and its scene on the plugin's own leaf file (configs/infection.toml)."""

from __future__ import annotations

import math
import warnings

import jax.numpy as jnp
import numpy as np
import pytest
from helpers import CONFIGS

from jaxleaf import Simulation, grid, pack
from jaxleaf.chemistry.solver import Chemistry, rates
from jaxleaf.mechanics.batch import BatchSimulation
from jaxleaf.models import Infection, get_model
from jaxleaf.models._base import has_host_housekeeping
from jaxleaf.models.infection import FUNGUS, VETO


def _load(sets=()):
    from jaxleaf import load_scene

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the file's VirtualLeaf parameters jaxleaf does not use
        return load_scene(CONFIGS / "infection.toml", sets=list(sets))


def _tissue(nx=3, ny=1, fungus=0, size=45.0):
    """A grid of square cells (side ``size``, two elements per side), cell ``fungus`` of type 2."""
    t = grid(nx, ny, size=size, sub=2)
    Infection().initial_conditions(t)
    t.cell["cell_type"][fungus] = FUNGUS
    return t


# ---------------------------------------------------------------------- the rules, by hand
def _cpp_derivs(m: Infection, t, stiff_of_cell, nan_cells=()):
    """Mesh::Derivatives with the plugin's CellDynamics and CelltoCellTransport, written out per
    wall as the C++ does (every element of a cell with the stiffness ``stiff_of_cell[c]``, NaN for
    ``nan_cells``; the boundary polygon: pathogen 0, NaN stiffness, area ``boundary_area``)."""
    A = t.areas()
    p = t.chem[:, 0]
    ct = t.cell["cell_type"]
    d = np.where(ct == FUNGUS, float(m.production), -float(m.decay) * p)
    topo = t.topology
    wl = np.zeros(len(topo.wall_keys))
    for h in range(len(topo.he_node)):
        if topo.he_side[h] == 0:
            wl[topo.he_wall[h]] += np.linalg.norm(t.pos[topo.he_next[h]] - t.pos[topo.he_node[h]])
    sval = {c: (math.nan if c in nan_cells else stiff_of_cell[c]) for c in range(t.n_cells)}
    sval[-1] = math.nan  # the boundary polygon's elements never get a stiffness
    Abp = float(m.boundary_area)
    for w, (c1, c2) in enumerate(topo.wall_cells.tolist()):
        length = 1.0 + wl[w]
        stiffness = (1.0 + sval[c1] * wl[w] + sval[c2] * wl[w]) / (2.0 * length)
        D = 0.00001 / stiffness if stiffness > 0.001 else 0.00001  # NaN > 0.001 is false
        a1 = A[c1] if c1 >= 0 else Abp
        a2 = A[c2] if c2 >= 0 else Abp
        p1 = p[c1] if c1 >= 0 else 0.0
        p2 = p[c2] if c2 >= 0 else 0.0
        phi = length * D * (p2 - p1)
        if c1 >= 0:
            d[c1] += a2 / (a1 + a2) * phi
        if c2 >= 0:
            d[c2] -= a1 / (a1 + a2) * phi
    return d


def test_infection_is_registered_and_has_a_host_hook():
    assert get_model("infection") is Infection
    assert has_host_housekeeping(Infection())
    assert Infection.cell_chemicals == ("pathogen", "c1")


def test_infection_derivatives_are_the_plugins():
    """Reactions and wall transport, margin walls draining into the boundary polygon included,
    against Mesh::Derivatives written out; cells of different areas and stiffness, one cell
    without stiffness (D undivided), and the first solve (no stiffness anywhere)."""
    t = _tissue(3, 2, fungus=1)
    t.pos[:, 0] *= np.where(t.pos[:, 0] > 50, 1.6, 1.0)  # cells of three widths
    t.chem[:, 0] = [0.3, 5.0, 0.02, 0.0, 1.1, 0.6]
    m = Infection(outside_sink=1)
    for stiff, nan_cells in [({c: s for c, s in enumerate([3.0, 3.0, 2.4, 1.8, 2.9, 3.0])}, (4,)),
                             ({c: 3.0 for c in range(6)}, tuple(range(6)))]:
        s_el = np.array([stiff[c] for c in t.topology.he_cell])
        s_el[np.isin(t.topology.he_cell, nan_cells)] = np.nan
        t.set_element_arrays(s_el, np.full(len(s_el), 20.0))
        got, _ = rates(m, pack(t), None, "physical")
        want = _cpp_derivs(m, t, stiff, nan_cells)
        np.testing.assert_allclose(np.asarray(got)[: t.n_cells, 0], want, rtol=1e-12, atol=1e-18)
        assert np.all(np.asarray(got)[: t.n_cells, 1] == 0.0)  # chemical 1: no rule


def test_infection_transport_conserves_and_soft_walls_pass_more():
    """Without reactions and outside drain the wall fluxes conserve sum(A p) (the plugin's
    A2 / (A1 + A2) factors); weakening the walls of the fungus's neighbour speeds its uptake."""
    t = _tissue(3, 1, fungus=0)
    t.pos[:, 0] *= np.where(t.pos[:, 0] > 50, 1.5, 1.0)
    t.chem[:, 0] = [4.0, 0.5, 0.0]
    m = Infection(production=0.0, decay=0.0)
    A = t.areas()
    uptake = []
    for s1 in (3.0, 1.8):
        s = np.where(t.topology.he_cell == 1, s1, 3.0)
        t.set_element_arrays(s, np.full(len(s), np.nan))
        dc = np.asarray(rates(m, pack(t), None, "physical")[0])[:3, 0]
        assert abs(np.sum(A * dc)) < 1e-12 * np.sum(A * np.abs(dc))
        uptake.append(dc[1])
    assert uptake[1] > uptake[0] > 0


def test_after_housekeeping_weakens_the_walls_of_infected_cells():
    """CellHouseKeeping's host half: level = min(p / 0.5, 1.2); cells above 0.1 (not the fungus)
    get stiffness 3 - level on every element and lose the veto, the others 3 and the veto; unset
    base lengths become 25, set ones stay."""
    t = _tissue(6, 1, fungus=5)
    t.chem[:, 0] = [0.0, 0.04, 0.06, 0.3, 1.0, 9.0]
    M = len(t.topology.he_node)
    base = np.where(np.arange(M) % 2 == 0, np.nan, 7.5)
    t.set_element_arrays(np.full(M, np.nan), base)
    assert Infection().after_housekeeping(t) is True
    stiff, bl = t.element_arrays()
    want_cell = np.array([3.0, 3.0, 3.0 - 0.12, 3.0 - 0.6, 1.8, 3.0])
    np.testing.assert_allclose(stiff, want_cell[t.topology.he_cell], rtol=0, atol=1e-15)
    np.testing.assert_array_equal(bl, np.where(np.isnan(base), 25.0, 7.5))
    assert t.cell[VETO].tolist() == [1.0, 1.0, 0.0, 0.0, 0.0, 1.0]


def test_only_the_fungus_grows_and_divides():
    t = _tissue(3, 1, fungus=1)
    s = pack(t)
    a = np.zeros(s.graph.cell_mask.shape[0])
    a[:3] = [2500.0, 2100.0, 1900.0]  # cells 0 and 1 above 2 * base_area: only 1 divides
    hk = Infection().housekeeping(s, jnp.asarray(a), jnp.asarray(1000.0))
    ta = np.asarray(hk.target_area)[:3]
    np.testing.assert_array_equal(ta - t.cell["target_area"], [0.0, 2.0, 0.0])
    assert np.asarray(hk.divide)[:3].tolist() == [False, True, False]


# ---------------------------------------------------------------------- what it is for
def _sim(production=2.0, capacity=None, seed=0, hook=True):
    """A 4 x 3 grid, the fungus in a corner, a fast pathogen (production 2, diffusion 1e-4) so
    the infection spreads within a few steps; mechanics off (the hook and the transport only)."""
    t = _tissue(4, 3, fungus=0)
    m = Infection(production=production, diffusion=1e-4)
    chem = Chemistry(m, rd_dt=10.0, convention="physical", dilution=False)
    chem.bind(t)
    sim = Simulation(t, mechanics=None, topology=None, housekeeping=chem.housekeeping,
                     chemistry=chem, seed=seed, capacity=capacity,
                     after_housekeeping=None if hook else (lambda tissue: False))
    return sim


def test_infection_spreads_from_the_fungus_and_weakens_the_walls_it_reaches():
    """Cells are infected (p > 0.05) in order of their distance from the fungus (in cells):
    its neighbours first; an infected cell's elements have 3 - min(p / 0.5, 1.2) in the tissue
    and in the device state, healthy cells 3; the fungus keeps 3."""
    sim = _sim()
    t = sim.tissue
    dist = np.array([i + j for j in range(3) for i in range(4)])  # grid steps from cell 0
    first = np.full(t.n_cells, -1)
    for k in range(1, 13):
        sim.step()
        p = t.chem[:, 0]
        first[(first < 0) & (p > 0.05) & (t.cell["cell_type"] != FUNGUS)] = k
        stiff, _ = t.element_arrays()
        level = np.minimum(p / 0.5, 1.2)
        inf = (level > 0.1) & (t.cell["cell_type"] != FUNGUS)
        np.testing.assert_allclose(stiff, np.where(inf, 3.0 - level, 3.0)[t.topology.he_cell],
                                   rtol=0, atol=1e-15)
        np.testing.assert_array_equal(np.asarray(sim.state.data.he_stiffness)[: len(stiff)], stiff)
    assert first[0] == -1
    reached = first[1:] > 0
    assert reached[dist[1:] == 1].all() and not reached.all(), first
    for d in range(1, dist.max()):
        a, b = first[dist == d], first[dist == d + 1]
        if (b > 0).any():
            assert a.max() <= b[b > 0].min(), (d, first)
    stiff, _ = t.element_arrays()
    assert stiff[t.topology.he_cell == 1].max() < 3.0
    assert stiff.min() >= 1.8


def test_the_hook_changes_the_run_and_a_batch_equals_single_runs():
    """Two members (production 2 and 3) run as one batch equal the same members run alone at
    the batch's capacity, bit for bit; without the hook (stiffness never set: D undivided) the
    pathogen spreads differently, so the batch did carry the hook's stiffness."""
    cap = _sim().capacity
    members = [_sim(2.0, cap, seed=1), _sim(3.0, cap, seed=2)]
    b = BatchSimulation(members, capacity=cap)
    b.run(6)
    assert [st.label for st in b.status] == ["ok", "ok"] and b.capacity == cap
    for m, prod in enumerate((2.0, 3.0)):
        ref = _sim(prod, cap, seed=m + 1)
        ref.run(6)
        got = b.sims[m].tissue
        np.testing.assert_array_equal(got.chem, ref.tissue.chem)
        np.testing.assert_array_equal(got.element_arrays()[0], ref.tissue.element_arrays()[0])
        assert got.step == ref.tissue.step == 6
    off = _sim(2.0, cap, seed=1, hook=False)
    assert off.after_housekeeping is not None
    off.run(6)
    assert np.isnan(off.tissue.element_arrays()[0]).all()
    assert not np.array_equal(off.tissue.chem, b.sims[0].tissue.chem)


# ---------------------------------------------------------------------- the scene
def test_infection_scene_is_the_plugins_file():
    """configs/infection.toml: pathogen_infection.xml, 47 cells (10 xylem, 36 procambium, the
    fungus 42), pathogen 0, no wall element values yet, base area 1000, the wall elements."""
    s = _load()
    t = s.tissue
    assert t.n_cells == 47 and t.chem_names == ("pathogen", "c1")
    assert np.bincount(t.cell["cell_type"]).tolist() == [10, 36, 1]
    assert np.nonzero(t.cell["cell_type"] == FUNGUS)[0].tolist() == [42]
    assert not t.chem.any() and np.isnan(t.element_arrays()[0]).all()
    assert t.base_area == 1000.0
    assert "wall_elements" in s.data["effects"]["enabled"]
    m = s.chemistry().model
    assert m.outside_sink == 1 and float(m.boundary_area) == 114163.0


@pytest.mark.slow  # ~1-2 min: the scene's first relaxation compiles
def test_infection_scene_from_the_cli(tmp_path):
    """``jaxleaf run configs/infection.toml`` for 40 steps: the pathogen has reached cells next
    to the fungus (p > 0.05, walls weakened below 3) and no cell far from it; the fungus grew."""
    from jaxleaf.cli import main as cli
    from jaxleaf.io.snapshot import read_snapshot
    from jaxleaf.models.infection import cell_wall_stiffness

    out = tmp_path / "run"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        code = cli.main(["run", str(CONFIGS / "infection.toml"), "--out", str(out), "--quiet",
                         "--no-pictures", "--set", "run.steps=40", "--set", "run.save_every=40"])
    assert code == 0
    t = read_snapshot(out / "frames" / "000040.npz")
    t0 = _load().tissue
    p = t.chem[:, 0]
    assert t.step == 40 and p[42] > 30
    nb = {c for k in t.topology.wall_keys if 42 in k for c in k if c not in (42, -1)}
    inf = np.nonzero((p > 0.05) & (t.cell["cell_type"] != FUNGUS))[0]
    assert len(inf) and set(inf.tolist()) <= nb, (inf, nb)
    stiff, base = t.element_arrays()
    want, _ = cell_wall_stiffness(Infection(), p, t.cell["cell_type"])
    np.testing.assert_allclose(stiff, want[t.topology.he_cell], rtol=0, atol=1e-15)
    assert stiff[np.isin(t.topology.he_cell, inf)].max() < 3.0
    assert np.isfinite(base).all()
    assert t.cell["target_area"][42] == pytest.approx(t0.cell["target_area"][42] + 80.0)


@pytest.mark.slow  # ~3 min: relaxation and chemistry compile, batched and alone
def test_infection_scene_batch_equals_single_runs():
    """The scene with its wall-element mechanics (where the hook's stiffness and base lengths
    act on the relaxation too, and walls yield in the first step): two seeds as one batch, 4
    steps, equal each seed run alone at the batch's capacity, bit for bit (base lengths to
    1e-14). Needed the batch's yield to carry the device's element values into the tissue
    (batch_members.sync_member), as Simulation._yield does."""
    scenes = [_load([f"run.seed={s}", "run.steps=4"]) for s in (1, 2)]
    sims = [sc.simulation() for sc in scenes]
    cap = sims[0].capacity.grow(sims[1].capacity)
    b = BatchSimulation(sims, capacity=cap)
    b.run(4)
    assert [st.label for st in b.status] == ["ok", "ok"] and b.capacity == cap
    for m, sc in enumerate(scenes):
        t = sc.initial_tissue()
        chem = sc.chemistry(t)
        ref = Simulation(t, params=sc.mech_params(), mechanics=sc.mechanics_options(),
                         topology=sc.topology_options(), housekeeping=sc.housekeeping(chem),
                         chemistry=chem, seed=sc.seed, capacity=cap)
        ref.run(4)
        got = b.sims[m].tissue
        assert ref.capacity == cap and got.cells == ref.tissue.cells
        np.testing.assert_array_equal(got.pos, ref.tissue.pos)
        np.testing.assert_array_equal(got.chem, ref.tissue.chem)
        (s_got, b_got), (s_ref, b_ref) = got.element_arrays(), ref.tissue.element_arrays()
        np.testing.assert_array_equal(s_got, s_ref)
        # base lengths: the vmapped plastic update rounds some l / elastic_limit 1 ulp apart from
        # the single run's (also without the hook; positions stay bit for bit)
        np.testing.assert_allclose(b_got, b_ref, rtol=1e-14, atol=0)
    assert not np.array_equal(b.sims[0].tissue.pos, b.sims[1].tissue.pos)
