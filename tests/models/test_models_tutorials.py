"""VirtualLeaf2021's Tutorial0, 1A, 1C, 1D, 3 and MyModel plugins (src/Models/<Name>/*.cpp)
against their C++ rules written out by hand, and their scenes on the plugins' own leaf files
(configs/tutorial0.toml, tutorial1a, tutorial1c, tutorial1d, tutorial3, my_model)."""

from __future__ import annotations

import warnings

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import CONFIGS

from jaxleaf import grid, pack
from jaxleaf.chemistry.solver import rates
from jaxleaf.mechanics.growth import ConstantGrowth
from jaxleaf.mechanics.topology import divide_cell
from jaxleaf.models import (
    MyModel,
    Tutorial0,
    Tutorial1A,
    Tutorial1C,
    Tutorial1D,
    Tutorial3,
    get_model,
)
from jaxleaf.models._base import margin_cells, set_chemicals
from jaxleaf.models.my_model import BUBBLE, bubble_cell, bubble_hue, next_bubble
from jaxleaf.models.tutorial3 import tutorial3_grey
from jaxleaf.models.tutorials import tutorial1c_stiffness, tutorial1d_colour


def _load(name, sets=()):
    from jaxleaf import load_scene

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the files' VirtualLeaf parameters jaxleaf does not use
        return load_scene(CONFIGS / f"{name}.toml", sets=list(sets))


def _run(name, sets=()):
    from jaxleaf import run

    return run(_load(name, sets), out=None, progress=False, render=False).tissue


def _hk(model, t, areas):
    s = pack(t)
    a = np.zeros(s.graph.cell_mask.shape[0])
    a[: t.n_cells] = areas
    hk = model.housekeeping(s, jnp.asarray(a), jnp.asarray(t.base_area))
    return s, hk


def test_the_models_are_registered():
    for name, cls in [("tutorial0", Tutorial0), ("tutorial1a", Tutorial1A),
                      ("tutorial1c", Tutorial1C), ("tutorial1d", Tutorial1D),
                      ("tutorial3", Tutorial3), ("my_model", MyModel)]:
        assert get_model(name) is cls


# ---------------------------------------------------------------------- Tutorial 0, 1A, 1D
def test_tutorial0_changes_nothing():
    """Every rule empty: target areas and types kept, no division even at 10 base areas, no
    chemicals (a file's are dropped)."""
    t = grid(3, 2, size=10.0)
    set_chemicals(t, ("x",), ())
    Tutorial0().initial_conditions(t)
    assert t.chem.shape == (6, 0)
    s, hk = _hk(Tutorial0(), t, np.full(6, 10 * t.base_area))
    np.testing.assert_array_equal(np.asarray(hk.target_area), np.asarray(s.data.target_area))
    np.testing.assert_array_equal(np.asarray(hk.cell_type), np.asarray(s.data.cell_type))
    assert not np.asarray(hk.divide).any()


def test_tutorial0_scene_is_virtualleafs_standard_init():
    """No DefaultLeafML: Mesh::StandardInit's CircularCell(0, 0, 10, 10), one decagon."""
    t = _load("tutorial0").tissue
    assert t.n_cells == 1 and len(t.cells[0]) == 10
    np.testing.assert_allclose(np.linalg.norm(t.pos, axis=1), 10.0, rtol=1e-12)


def test_tutorial1a_grows_every_cell_and_never_divides():
    """EnlargeTargetArea(cell_expansion_rate) on every live cell; no Divide call, so no cell
    divides whatever its area; padding untouched."""
    t = grid(3, 2, size=10.0)
    m = Tutorial1A.from_params({"cell_expansion_rate": 5.0})
    s, hk = _hk(m, t, np.array([1.0, 2.5, 10.0, 100.0, 0.5, 3.0]) * t.base_area)
    ta = np.asarray(hk.target_area)
    np.testing.assert_allclose(ta[:6], t.cell["target_area"] + 5.0, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(ta[6:], np.asarray(s.data.target_area)[6:])
    assert not np.asarray(hk.divide).any()


def test_tutorial1d_is_tutorial1b_and_colours_by_relative_area():
    """Growth and division exactly ConstantGrowth's (Tutorial 1B); SetCellColor blue strictly
    above area / base_area 1.8."""
    t = grid(3, 2, size=10.0)
    areas = np.array([1.0, 1.8, 1.81, 2.0, 2.01, 3.0]) * t.base_area
    _, hk = _hk(Tutorial1D(), t, areas)
    s = pack(t)
    a = np.zeros(s.graph.cell_mask.shape[0])
    a[:6] = areas
    ref = ConstantGrowth(cell_expansion_rate=5.0, rel_cell_div_threshold=2.0)(
        s, jnp.asarray(a), jnp.asarray(t.base_area))
    np.testing.assert_array_equal(np.asarray(hk.target_area), np.asarray(ref.target_area))
    np.testing.assert_array_equal(np.asarray(hk.divide), np.asarray(ref.divide))
    assert np.asarray(hk.divide)[:6].tolist() == [False] * 4 + [True] * 2
    # colours from real areas: scale cells so their area ratios are the ones above
    t2 = grid(1, 1, size=10.0)
    t2.base_area = t2.areas()[0] / 1.8
    assert tutorial1d_colour(t2).tolist() == [0]  # 1.8 exactly: green
    t2.base_area = t2.areas()[0] / 1.81
    assert tutorial1d_colour(t2).tolist() == [1]


# ---------------------------------------------------------------------- Tutorial 1C
def _cpp_ring(k):
    """LoopWallElements + ``(*p_stiffness) += 0.1`` from 2, one double addition at a time."""
    out, s = [], 2.0
    for _ in range(k):
        out.append(s)
        s = s + 0.1
    return out


def test_tutorial1c_stiffness_follows_each_ring_and_shows_in_the_state():
    """Element ring[i] -> ring[i+1] of every cell gets 2 + 0.1 i (accumulated as the C++), its
    twin in the neighbour its own value; base lengths are kept; the packed state carries the
    values (he_stiffness) for the wall_elements term. Set by the housekeeping hook, not by the
    initial conditions (VirtualLeaf's first relaxation has none)."""
    from jaxleaf.io.leafml import read_leafml
    from jaxleaf.models._base import has_host_housekeeping

    t = read_leafml(CONFIGS / "leaves" / "smalltissue.xml.gz")
    M = len(t.topology.he_node)
    base = np.linspace(1.0, 2.0, M)
    t.set_element_arrays(np.full(M, np.nan), base)
    m = Tutorial1C()
    m.initial_conditions(t)
    assert np.isnan(t.element_arrays()[0]).all()
    assert has_host_housekeeping(m) and not has_host_housekeeping(Tutorial1A())
    assert m.after_housekeeping(t) is True
    lens = sorted({len(r) for r in t.cells})
    assert len(lens) >= 2  # rings of different lengths
    stiff, bl = t.element_arrays()
    np.testing.assert_array_equal(bl, base)
    for c, ring in enumerate(t.cells):
        want = _cpp_ring(len(ring))
        for i, a in enumerate(ring):
            b = ring[(i + 1) % len(ring)]
            assert t.elements[(a, b)][0] == want[i]  # bit for bit
    assert _cpp_ring(10)[9] != 2.9  # the accumulation is not 2 + 0.1 * 9 in floating point
    s = pack(t)
    np.testing.assert_array_equal(np.asarray(s.data.he_stiffness)[:M], stiff)
    assert np.isnan(np.asarray(s.data.he_stiffness)[M:]).all()
    # the two sides of an internal wall carry different values in general
    topo = t.topology
    twin = topo.he_twin
    inner = np.nonzero(twin >= 0)[0]
    assert np.any(stiff[inner] != stiff[twin[inner]])


def test_tutorial1c_renumbers_the_rings_after_a_division():
    """At the housekeeping after a division every ring is numbered again from its first node,
    the daughters' included; cells whose rings the division did not change keep their values."""
    t = grid(3, 1, size=10.0, sub=2)
    t.pos[:, 0] *= 2.0  # 20 x 10 cells: cell 0's cut runs from margin to margin
    m = Tutorial1C()
    m.initial_conditions(t)
    m.after_housekeeping(t)
    before = dict(t.elements)
    r = divide_cell(t, 0, 3.09017, 0.05)
    assert r is not None
    m.on_divide(t, [r])
    m.after_housekeeping(t)
    for ring in t.cells:
        want = _cpp_ring(len(ring))
        got = [t.elements[(a, ring[(i + 1) % len(ring)])][0] for i, a in enumerate(ring)]
        assert got == want
    assert t.n_cells == 4
    for c in (1, 2):
        ring = t.cells[c]
        for i, a in enumerate(ring):
            k = (a, ring[(i + 1) % len(ring)])
            assert t.elements[k][0] == before[k][0]
    # the plugin's housekeeping is Tutorial 1B's
    _, hk = _hk(m, t, np.array([1.0, 2.5, 1.5, 2.0]) * t.base_area)
    assert np.asarray(hk.divide)[:4].tolist() == [False, True, False, False]


def test_tutorial1c_scene_uses_the_wall_element_mechanics():
    """configs/tutorial1c.toml: VirtualLeaf's tutorial1_init.xml (one decagon), the
    wall_elements term with VirtualLeaf2021's default modulus and limit; no stiffness before
    the first housekeeping (as VirtualLeaf's first relaxation), the ring values after it."""
    s = _load("tutorial1c")
    t = s.tissue
    assert t.n_cells == 1 and len(t.cells[0]) == 10
    assert "wall_elements" in s.data["effects"]["enabled"]
    assert "wall_springs" not in s.data["effects"]["enabled"]
    stiff, base = t.element_arrays()
    assert np.isnan(stiff).all() and np.isnan(base).all()
    np.testing.assert_allclose(t.base_area, 293.893)
    sim = _load("tutorial1c", ["run.steps=1"]).simulation()
    sim.run(1)
    t = sim.tissue
    stiff, base = t.element_arrays()
    assert stiff.tolist() == _cpp_ring(len(t.cells[0])) and np.isfinite(base).all()
    np.testing.assert_array_equal(np.asarray(sim.state.data.he_stiffness)[: len(stiff)], stiff)


@pytest.mark.slow  # ~35 s on the shared 2-core machine (the yields' repacks compile)
def test_tutorial1c_assigns_the_stiffness_in_every_housekeeping():
    """VirtualLeaf's CellHouseKeeping numbers every ring in every housekeeping, so elements a
    yield inserted during the relaxation have their ring value after the step (before the hook
    they kept the old values until the next division). Grown fast, with a low yielding
    threshold (elements longer than 1.5 target lengths), so that walls yield: at
    the end of every step without a division, every element carries its ring value, and
    yielding did insert nodes."""
    sim = _load("tutorial1c", ["model.cell_expansion_rate=40", "model.rel_cell_div_threshold=100",
                               "topology.yielding_threshold=1.5", "run.steps=3"]).simulation()
    m = sim.chemistry.model
    n0 = sim.tissue.n_nodes
    checked = []

    def check(s, rec):
        if rec["divisions"] == 0:
            want = tutorial1c_stiffness(s.tissue)
            np.testing.assert_array_equal(s.tissue.element_arrays()[0], want)
            checked.append(rec["step"])

    sim.run(3, callback=check)
    assert len(checked) == 3 and sim.tissue.n_nodes > n0, (checked, sim.tissue.n_nodes)
    assert float(m.stiffness_step) == 0.1


@pytest.mark.slow
def test_tutorial1c_stiffness_gradient_shapes_the_cell():
    """What the stiffness is for: along a ring it rises from 2 to 2.9, so the soft end of the
    ring stretches more (and its base lengths grow plastically more) than the stiff end. One
    cell, 150 steps without division (threshold 100), against the same run with every element
    at 2 (stiffness_step 0), seeds 1 and 2: the soft half of the ring is > 10 % longer than
    the stiff half, and clearly more so than with uniform stiffness."""
    sets = ["run.steps=150", "run.max_cells=0", "model.rel_cell_div_threshold=100",
            "effects.enabled=['area','wall_elements','growth','chemistry']"]
    for seed in (1, 2):
        ratio = {}
        for step in (0.1, 0.0):
            t = _run("tutorial1c", sets + [f"run.seed={seed}", f"model.stiffness_step={step}"])
            assert t.n_cells == 1 and len(t.cells[0]) == 10
            topo = t.topology
            ln = np.linalg.norm(t.pos[topo.he_next] - t.pos[topo.he_node], axis=1)
            stiff, base = t.element_arrays()
            assert np.isfinite(base).all()  # plastic base lengths set on every element
            ratio[step] = ln[:5].sum() / ln[5:].sum()
        assert ratio[0.1] > 1.1 and ratio[0.1] > ratio[0.0] + 0.05, (seed, ratio)


# ---------------------------------------------------------------------- MyModel (Bubbles)
def _bubble_tissue(i1=4):
    t = grid(3, 3, size=10.0)
    m = MyModel.from_params({"i1": i1})
    m.initial_conditions(t)
    return t, m


def test_my_model_grows_only_cell_i1():
    """Below ten base areas: only cell i1 gets A_T += 10; nothing divides; i1 stays."""
    t, m = _bubble_tissue(4)
    assert t.cell["cell_type"].tolist() == [0, 0, 0, 0, BUBBLE, 0, 0, 0, 0]
    assert bubble_cell(t) == 4
    s, hk = _hk(m, t, np.array([20.0] * 9) * t.base_area * np.r_[[1] * 4, [0.49], [1] * 4])
    want = t.cell["target_area"].copy()
    want[4] += 10.0
    np.testing.assert_allclose(np.asarray(hk.target_area)[:9], want, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(np.asarray(hk.cell_type), np.asarray(s.data.cell_type))
    assert not np.asarray(hk.divide).any()


def test_my_model_switches_at_ten_base_areas_to_randomnumber():
    """Area > 10 base areas: SetTargetArea(BaseArea()) and i1 = RandomNumber(NCells), uniform
    over 1..NCells: over many steps every index 1..8 is drawn, 0 never, and NCells (9, no cell)
    leaves no growing cell; a new i1 above the old one grows in the same step."""
    t, m = _bubble_tissue(4)
    s = pack(t)
    C = s.graph.cell_mask.shape[0]
    a = np.zeros(C)
    a[:9] = t.base_area
    a[4] = 10.01 * t.base_area
    hk_fn = jax.jit(lambda st, a, b: m.housekeeping(st, a, b))
    seen = []
    for step in range(300):
        st = eqx.tree_at(lambda x: x.data.step, s, jnp.asarray(step, s.data.step.dtype))
        hk = hk_fn(st, jnp.asarray(a), jnp.asarray(t.base_area))
        ta = np.asarray(hk.target_area)
        ct = np.asarray(hk.cell_type)[:9]
        assert ta[4] == t.base_area  # back to the base area
        new = np.nonzero(ct == BUBBLE)[0]
        assert len(new) <= 1 and ct[4] == (BUBBLE if new.tolist() == [4] else 0)
        seen.append(int(new[0]) if len(new) else 9)
        if len(new) and new[0] > 4:  # reached later in VirtualLeaf's loop: grows now
            assert ta[new[0]] == t.cell["target_area"][new[0]] + 10.0
        elif len(new) and new[0] < 4:
            assert ta[new[0]] == t.cell["target_area"][new[0]]
    assert set(seen) == set(range(1, 10))  # 1..NCells, never 0
    assert abs(np.mean(seen) - 5.0) < 0.5  # uniform: mean (1 + 9) / 2
    # next_bubble is RandomNumber: floor(u * n) + 1
    keys = jax.random.split(jax.random.PRNGKey(3), 4000)
    v = np.asarray(jax.vmap(lambda k: next_bubble(k, 5))(keys))
    assert v.min() == 1 and v.max() == 5 and abs(np.bincount(v)[1:].std() / 800) < 0.06


def test_my_model_refuses_types_it_cannot_carry_and_colours_as_the_plugin():
    t = grid(2, 2, size=10.0)
    t.cell["cell_type"][1] = 2
    with pytest.raises(ValueError, match="cell types \\[0, 2\\]; allowed: all 0"):
        MyModel().initial_conditions(t)
    t = grid(2, 2, size=10.0)
    MyModel.from_params({"i1": 4}).initial_conditions(t)  # i1 = NCells: no such cell
    assert bubble_cell(t) is None
    t.base_area = t.areas()[0] / 5.0  # half way to ten base areas
    assert bubble_hue(t).tolist() == [30] * 4
    t.base_area = t.areas()[0] / 12.0
    assert bubble_hue(t).tolist() == [0] * 4


@pytest.mark.slow
def test_my_model_scene_blows_one_bubble_after_another():
    """VirtualLeaf's smalltissue.xml (64 cells): cell 0 swells past ten base areas in ~260
    steps, then shrinks back and another cell (index 1..63) grows; no cell divides."""
    s = _load("my_model", ["run.steps=300"])
    t = s.tissue
    assert t.n_cells == 64 and bubble_cell(t) == 0
    np.testing.assert_allclose(t.base_area, 293.893)
    sim = s.simulation()
    peak = {"a0": 0.0, "switch": None}

    def cb(sim, rec):
        peak["a0"] = max(peak["a0"], float(sim.tissue.areas()[0]))
        if peak["switch"] is None and bubble_cell(sim.tissue) != 0:
            peak["switch"] = rec["step"]

    sim.run(300, callback=cb)
    assert sim.tissue.n_cells == 64
    assert peak["a0"] > 10 * t.base_area and peak["switch"] is not None
    b = bubble_cell(sim.tissue)
    assert b is None or 1 <= b < 64
    assert sim.tissue.cell["target_area"][0] == t.base_area  # reset, never chosen again


# ---------------------------------------------------------------------- Tutorial 3
def _t3_tissue(seed=3):
    t = grid(3, 3, size=10.0, sub=2)
    m = Tutorial3.from_params({"D": [1e-2, 0.0], "outside_sink": 1.0})
    m.initial_conditions(t)
    rng = np.random.default_rng(seed)
    t.chem[:, 0] = rng.uniform(0.1, 3.0, t.n_cells)
    for k in t.wall_state:
        t.wall_state[k] = rng.uniform(0.0, 1.0, (2, 2))
    t.cell["cell_type"][2] = 1
    return t, m


@pytest.mark.parametrize("sink", [0.0, 1.0])
def test_tutorial3_rhs_is_the_plugins_by_hand(sink):
    """CelltoCellTransport + CellDynamics (VirtualLeaf's convention, mesh.cpp Derivatives) by
    hand: per wall, dc1 += L D (c2 - c1) + transport T21 c2/(ka+c2) - transport T12 c1/(ka+c1)
    with transporter 1 of each side; the type-1 cell makes leaf_tip_source; a margin wall sees
    a zero-hormone outside (outside_sink 1) or nothing (0); chemical 1 never changes."""
    t, m = _t3_tissue()
    m = Tutorial3.from_params({"D": [1e-2, 0.0], "outside_sink": sink})
    dc, dw = rates(m, pack(t), convention="virtualleaf")
    c = t.chem[:, 0]
    want = np.zeros(t.n_cells)
    want[2] += 0.001
    topo = t.topology

    def eff(x, tr):
        return 0.36 * tr * x / (1.0 + x)

    he_len = np.linalg.norm(t.pos[topo.he_next] - t.pos[topo.he_node], axis=1)
    for w, key in enumerate(topo.wall_keys):
        c1, c2 = key[0], key[1]
        L = he_len[(topo.he_wall == w) & (topo.he_cell == c1)].sum()  # the wall's elements
        tr = t.wall_state[key][:, 1]
        if c2 < 0:
            want[c1] += sink * (L * 1e-2 * (0.0 - c[c1]) - eff(c[c1], tr[0]))
            continue
        phi = L * 1e-2 * (c[c2] - c[c1]) + eff(c[c2], tr[1]) - eff(c[c1], tr[0])
        want[c1] += phi
        want[c2] -= phi
    np.testing.assert_allclose(np.asarray(dc)[: t.n_cells, 0], want, rtol=1e-11, atol=1e-14)
    assert np.all(np.asarray(dc)[:, 1] == 0.0) and np.all(np.asarray(dw) == 0.0)
    assert tutorial3_grey(t)[0] == 1.0 - c[0] / (1.0 + c[0])


def test_tutorial3_housekeeping_is_the_plugins():
    """One cell: A_T += cell_expansion_rate whatever its hormone; more cells: A_T += c * rate;
    division at area > 2 base areas."""
    t = grid(1, 1, size=10.0)
    m = Tutorial3()
    m.initial_conditions(t)
    t.chem[:, 0] = 0.0
    _, hk = _hk(m, t, np.array([2.01 * t.base_area]))
    assert float(hk.target_area[0]) == t.cell["target_area"][0] + 10.0
    assert bool(hk.divide[0])
    t, m = _t3_tissue()
    areas = np.full(9, 1.5 * t.base_area)
    areas[7] = 2.1 * t.base_area
    _, hk = _hk(m, t, areas)
    np.testing.assert_allclose(np.asarray(hk.target_area)[:9],
                               t.cell["target_area"] + 10.0 * t.chem[:, 0], rtol=1e-15)
    assert np.nonzero(np.asarray(hk.divide))[0].tolist() == [7]


def test_tutorial3_on_divide_keeps_the_source_on_the_margin():
    """OnDivide: the first division (NCells 2) makes the new cell (daughter1) the source and
    then, both daughters being on the margin, picks one at random (both outcomes over seeds);
    a source whose cut leaves one daughter inside hands the role to the margin daughter; a
    type-0 division changes no type."""
    got = set()
    for seed in range(8):
        t = grid(1, 1, size=10.0, sub=2)
        m = Tutorial3.from_params({"division_seed": seed})
        m.initial_conditions(t)
        r = divide_cell(t, 0, 3.09017, 0.05)
        m.on_divide(t, [r])
        ct = t.cell["cell_type"]
        assert sorted(ct.tolist()) == [0, 1]
        got.add(int(np.argmax(ct)) == r.daughter)
    assert got == {True, False}
    # a tall margin cell in the middle of the top row: the short-axis cut is horizontal
    for src_type in (1, 0):
        t = grid(3, 3, size=10.0, sub=2)
        t.pos[:, 1] *= 2.0
        m = Tutorial3()
        m.initial_conditions(t)
        t.cell["cell_type"][7] = src_type
        r = divide_cell(t, 7, 3.09017, 0.05)
        m.on_divide(t, [r])
        edge = margin_cells(t)
        d = (r.daughter, r.parent)
        assert edge[d[0]] != edge[d[1]]  # one daughter inside
        ct = t.cell["cell_type"]
        if src_type:
            assert ct[d[0]] + ct[d[1]] == 1 and ct[d[0] if edge[d[0]] else d[1]] == 1
        else:
            assert ct.sum() == 0


def test_tutorial3_scene_reads_the_files_hormone_and_carriers():
    """configs/tutorial3.toml: VirtualLeaf's tutorial3_init.xml, 293 type-0 cells with hormone
    1 and c1 0, carriers (transporter 1) on the internal walls only, transporter 0 empty."""
    t = _load("tutorial3").tissue
    assert t.n_cells == 293 and t.chem_names == ("hormone", "c1")
    assert t.wall_chem_names == ("tr0", "carrier")
    assert np.all(t.chem[:, 0] == 1.0) and np.all(t.chem[:, 1] == 0.0)
    assert np.all(t.cell["cell_type"] == 0)
    w = t.wall_chem_array()
    margin = np.array([k[1] < 0 for k in t.topology.wall_keys])
    assert np.all(w[:, :, 0] == 0.0) and np.all(w[margin] == 0.0)
    assert w[:, :, 1].max() == 0.611267


@pytest.mark.slow
def test_tutorial3_scene_hormone_follows_the_carriers_and_growth_follows_the_hormone():
    """What the model is for, on the file: after one step (t = 10) the hormone has moved where
    the file's carriers pump it (cells' change against their net active influx at c = 1,
    correlation > 0.9), and each cell's target area grew by 10 x its hormone (VirtualLeaf's
    housekeeping runs after the solve here: README, "Where jaxleaf differs")."""
    s = _load("tutorial3", ["run.steps=1", "effects.enabled=['area','wall_springs','growth',"
                            "'chemistry']"])
    t0 = s.tissue
    topo = t0.topology
    influx = np.zeros(t0.n_cells)
    for key, v in t0.wall_state.items():
        c1, c2 = key[0], key[1]
        e = 0.36 * v[:, 1] * 0.5  # transport T c / (ka + c) at c = 1
        influx[c1] -= e[0]
        if c2 >= 0:
            influx[c2] += e[0] - e[1]
            influx[c1] += e[1]
    ta0 = t0.cell["target_area"].copy()
    from jaxleaf import run

    t = run(s, out=None, progress=False, render=False).tissue
    assert t.n_cells == 293 and topo is not None
    dc = t.chem[:, 0] - 1.0
    assert np.corrcoef(dc, influx)[0, 1] > 0.9
    np.testing.assert_allclose(t.cell["target_area"] - ta0, 10.0 * t.chem[:, 0], rtol=1e-9)


# ---------------------------------------------------------------------- scene runs
@pytest.mark.slow
def test_tutorial0_and_1a_scenes_on_their_starts():
    """Tutorial0 from StandardInit, 20 steps: one cell, target area untouched (it only relaxes).
    Tutorial1A on tutorial1_init.xml, 40 steps: still one cell, target area + 5 per step, and
    the cell has swollen."""
    s0 = _load("tutorial0")
    ta0 = s0.tissue.cell["target_area"].copy()
    from jaxleaf import run

    t = run(s0, out=None, progress=False, render=False).tissue
    assert t.n_cells == 1 and t.step == 20
    np.testing.assert_array_equal(t.cell["target_area"], ta0)
    s1 = _load("tutorial1a", ["run.steps=40"])
    ta1, a1 = s1.tissue.cell["target_area"].copy(), s1.tissue.areas().copy()
    t = run(s1, out=None, progress=False, render=False).tissue
    assert t.n_cells == 1
    np.testing.assert_allclose(t.cell["target_area"], ta1 + 40 * 5.0, rtol=1e-12)
    assert t.areas()[0] > 1.15 * a1[0]


@pytest.mark.slow
def test_tutorial1d_scene_divides_and_colours():
    """Tutorial1D on tutorial1_init.xml to at least 8 cells, coloured by the 1.8 base-area
    rule (both colours present: cells between divisions)."""
    t = _run("tutorial1d", ["run.max_cells=8"])
    assert t.n_cells >= 8
    rel = t.areas() / t.base_area
    col = tutorial1d_colour(t)
    np.testing.assert_array_equal(col, (rel > 1.8).astype(int))
    assert rel.max() < 2.0 * 1.5  # cells divide near twice the base area
