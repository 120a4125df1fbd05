"""VirtualLeaf2021's LateralRoot and CellTypes plugins (src/Models/LateralRoot/lateralRoot.cpp,
src/Models/CellTypes/CellTypes.cpp) against the C++ rules, on hand-made tissues and on
VirtualLeaf's own lateralRoot.xml (configs/lateral_root.toml, configs/cell_types.toml)."""

from __future__ import annotations

import json
import warnings

import jax.numpy as jnp
import numpy as np
import pytest
from helpers import CONFIGS, REPO

from jaxleaf import MechParams, grid, pack
from jaxleaf.chemistry.solver import Chemistry
from jaxleaf.mechanics.simulate import MechanicsOptions, Simulation
from jaxleaf.mechanics.topology import divide_cell
from jaxleaf.models import CellTypes, LateralRoot, get_model
from jaxleaf.models._base import set_chemicals
from jaxleaf.models.cell_types import CELL_TYPE_RGB, cell_type_colours, cell_type_rgb
from jaxleaf.models.lateral_root import _centroid, active, lateral_root_colour


def _load(name, sets=()):
    from jaxleaf import load_scene

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the file's VirtualLeaf parameters jaxleaf does not use
        return load_scene(CONFIGS / f"{name}.toml", sets=list(sets))


def _founder_tissue(types, c0, nx=3, ny=2):
    t = grid(nx, ny, size=10.0, sub=2)
    set_chemicals(t, ("c0",), (), values=np.asarray(c0, float)[:, None])
    t.cell["cell_type"] = np.asarray(types, np.int32)
    return t


# ---------------------------------------------------------------------- LateralRoot
def test_lateral_root_housekeeping_is_the_plugins():
    """CellHouseKeeping by hand: a type-3 cell with c0 > 0.5 or c0 < 0.001 gets A_T += 20 and
    divides when its area exceeds 2 * base_area; the thresholds are strict (0.5 and 0.001 are
    inactive); type 0 never grows or divides, whatever its c0 or area."""
    types = [3, 3, 3, 3, 3, 0]
    c0 = [2.25, 0.49, 0.0005, 0.001, 0.5, 1.0]
    t = _founder_tissue(types, c0)
    m = LateralRoot.from_params({"cell_expansion_rate": 20.0, "rel_cell_div_threshold": 2.0})
    s = pack(t)
    C = s.graph.cell_mask.shape[0]
    base = t.base_area  # 100: the mean area of the 10 x 10 cells
    a = np.zeros(C)
    a[:6] = np.array([2.01, 5.0, 1.99, 5.0, 5.0, 5.0]) * base
    hk = m.housekeeping(s, jnp.asarray(a), jnp.asarray(base))
    want_ta = t.cell["target_area"] + np.array([20.0, 0, 20.0, 0, 0, 0])
    np.testing.assert_allclose(np.asarray(hk.target_area)[:6], want_ta, rtol=0, atol=1e-12)
    assert np.asarray(hk.divide)[:6].tolist() == [True, False, False, False, False, False]
    assert not np.asarray(hk.divide)[6:].any()  # padding
    np.testing.assert_array_equal(np.asarray(hk.cell_type), np.asarray(s.data.cell_type))
    # SetCellColor: red (1) active founders, green (2) inactive founders, blue (0) the rest
    assert lateral_root_colour(t).tolist() == [1, 2, 1, 2, 2, 0]


def test_lateral_root_on_divide_gives_the_left_daughter_049():
    """OnDivide: the daughter with the smaller area-centroid x gets c0 = 0.49, the other 1; both
    branches of the C++ ``if`` (new cell on the left / on the right: the same tissue turned by
    180 degrees); a type-0 division leaves c0 alone."""
    new_on_left = []
    for flip in (1.0, -1.0):
        t = _founder_tissue([3, 0], [2.25, 0.7], nx=2, ny=1)
        t.pos[:, 0] *= 2.0  # 20 x 10 cells: the short-axis cut is vertical (left | right)
        t.pos *= flip
        r = divide_cell(t, 0, 3.09017, 0.05)
        assert r is not None
        LateralRoot().on_divide(t, [r])
        x = {i: _centroid(t.pos[t.cells[i]])[0] for i in (r.parent, r.daughter)}
        left = min(x, key=x.get)
        right = max(x, key=x.get)
        assert t.chem[left, 0] == 0.49 and t.chem[right, 0] == 1.0
        new_on_left.append(left == r.daughter)
        assert t.cell["cell_type"][r.daughter] == 3
        q = divide_cell(t, 1, 3.09017, 0.05)  # the type-0 cell
        assert q is not None
        LateralRoot().on_divide(t, [q])
        assert t.chem[q.parent, 0] == t.chem[q.daughter, 0] == 0.7
    assert sorted(new_on_left) == [False, True]
    # the area centroid (CellBase::Centroid), not the vertex mean: a trapezoid
    p = np.array([[0.0, 0.0], [3.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
    # = unit square (centroid 0.5, 0.5) + triangle (1,0) (3,0) (1,1) (5/3, 1/3), areas 1 and 1
    np.testing.assert_allclose(_centroid(p), [13 / 12, 5 / 12], rtol=1e-14)


def _founder_run(steps, terms=("area", "wall_springs"), rule="per_element"):
    """A 3 x 3 grid with an active founder in the middle (c0 = 0, VirtualLeaf's value of a cell
    without <chem>), growing fast enough to divide every few steps; each division is checked
    by :func:`_run_checking_divisions`."""
    t = grid(3, 3, size=10.0, sub=2)
    m = LateralRoot(cell_expansion_rate=60.0)
    chem = Chemistry(m, rd_dt=1.0, convention="virtualleaf")
    chem.initial_conditions(t)
    t.cell["cell_type"][4] = 3
    ta0 = t.cell["target_area"].copy()
    sim = Simulation(t, params=MechParams(mc_stepsize=1.0),
                     mechanics=MechanicsOptions(terms=terms, element_rule=rule,
                                                criterion="fixed", max_sweeps=15),
                     housekeeping=chem.housekeeping, chemistry=chem, seed=0)
    events = _run_checking_divisions(sim, steps)
    return sim.tissue, ta0, events


def _run_checking_divisions(sim, steps):
    """Run ``sim`` for ``steps`` growth steps, stopping after every division (``advance``
    returns there, right after the housekeeping that divided: the positions OnDivide saw), and
    check each against the plugin: only the one active founder divided, once; its daughters
    keep type 3; the one with the smaller area-centroid x has c0 = 0.49, the other 1; stopped
    cells keep 0.49 and never divide; no passive cell divides. Returns the number of
    divisions."""
    done = events = 0
    while done < steps:
        t = sim.tissue
        n0 = t.n_cells
        ctype = t.cell["cell_type"].copy()
        act = np.nonzero(active(t.chem[:, 0], ctype))[0]
        stopped = np.nonzero((ctype == 3) & ~active(t.chem[:, 0], ctype))[0]
        assert len(act) == 1  # one tip at a time
        done += len(sim.advance(steps - done))
        t = sim.tissue
        if t.n_cells == n0:
            continue
        events += 1
        assert t.n_cells == n0 + 1, "only the active founder divides, once per step"
        new, old = n0, int(act[0])
        assert t.cell["cell_type"][new] == 3 and t.cell["cell_type"][old] == 3
        x = {i: _centroid(t.pos[t.cells[i]])[0] for i in (new, old)}
        left, right = sorted(x, key=x.get)
        assert t.chem[left, 0] == 0.49 and t.chem[right, 0] == 1.0
        np.testing.assert_array_equal(t.chem[stopped, 0], 0.49)
        np.testing.assert_array_equal(t.cell["cell_type"][:n0], ctype)
    return events


@pytest.mark.slow
@pytest.mark.parametrize("terms, rule", [
    (("area", "wall_springs"), "per_element"),
    (("area", "wall_elements"), "virtualleaf_corner"),  # the scene's mechanics
])
def test_lateral_root_founder_divides_into_a_file_with_one_active_tip(terms, rule):
    """What the model is for, on the classic springs and on VirtualLeaf2021's wall elements:
    only the founder lineage divides, each division as OnDivide says (the left daughter stops
    at c0 = 0.49, the right one goes on at 1: checked at every division); at the end exactly
    one type-3 cell is active; passive cells keep their target areas. With wall elements, the
    divisions give the elements at their cut points a stiffness (1, the cell's wall stiffness:
    VirtualLeaf2021's ``WallElementInfo::updateFrom``), so the element formula takes part."""
    t, ta0, n_div = _founder_run(40, terms, rule)
    assert n_div >= 3 and n_div == t.n_cells - 9
    ctype = t.cell["cell_type"]
    assert int((ctype == 3).sum()) == 1 + n_div
    c0 = t.chem[ctype == 3, 0]
    assert sorted(c0.tolist()) == [0.49] * n_div + [1.0]
    np.testing.assert_array_equal(t.cell["target_area"][:9][ctype[:9] == 0], ta0[ctype[:9] == 0])
    assert np.all(t.chem[ctype == 0, 0] == 0.0)
    stiff, base = t.element_arrays()
    if "wall_elements" in terms:
        assert np.isfinite(stiff).sum() >= 2 * n_div
        assert np.all(stiff[np.isfinite(stiff)] == 1.0)
        assert np.all(np.isfinite(base))  # every element has a base length (plastic update)
    else:
        assert not np.isfinite(stiff).any()


def test_lateral_root_and_cell_types_scenes_take_the_files_mechanics():
    """Both scenes run the mechanics VirtualLeaf2021 runs on lateralRoot.xml: its
    compatibility_level (65535) asks for wall elements (``mechanics_terms``), with the file's
    elastic_modulus and VirtualLeaf's DEFAULT_ELASTIC_LIMIT 1.15 (the file has no
    elastic_limit), VirtualLeaf's per-corner rule, and the file's other mechanical values."""
    from jaxleaf import read_leafml
    from jaxleaf.io.leafml import mechanics_terms

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        _, par = read_leafml(CONFIGS / "leaves" / "lateralRoot.xml.gz", with_params=True)
        want = mechanics_terms(par, warn=False)
    assert want == ("area", "wall_elements") and "elastic_limit" not in par
    for name in ("lateral_root", "cell_types"):
        s = _load(name)
        assert tuple(s.mechanics_options().terms) == want
        assert s.mechanics_options().element_rule == "virtualleaf_corner"
        m = s["mechanics"]
        assert m["elastic_modulus"] == par["elastic_modulus"] == 50.0
        assert m["elastic_limit"] == 1.15
        for k in ("lambda_length", "T", "mc_stepsize", "energy_threshold",
                  "rel_perimeter_stiffness", "edge_rest_length"):
            assert m[k] == par[k], k


def test_lateral_root_scene_reads_the_founder_from_the_file():
    """configs/lateral_root.toml is VirtualLeaf's lateralRoot.xml: 164 cells, cell 131 the only
    type-3 cell with c0 = 2.251808 (the file's <chem>), every other c0 0; the file's parameters."""
    s = _load("lateral_root")
    t = s.tissue
    assert t.n_cells == 164 and t.chem_names == ("c0",)
    assert np.nonzero(t.cell["cell_type"] == 3)[0].tolist() == [131]
    assert t.chem[131, 0] == 2.251808 and np.count_nonzero(t.chem[:, 0]) == 1
    np.testing.assert_allclose(t.base_area, 279.1709374039569)
    assert isinstance(get_model("lateral_root")(), LateralRoot)


@pytest.mark.slow
def test_lateral_root_scene_founder_lays_down_stopped_cells():
    """VirtualLeaf's file on the scene's wall-element mechanics, 160 steps: the founder (area
    269, A_T += 20 per step) divides past 2 * 279.17, every division as OnDivide says (checked
    at each one), and its lineage is one active tip cell and stopped (0.49) cells; nothing else
    divides; the divisions' cut points carry stiffness 1."""
    s = _load("lateral_root")
    assert s.mechanics_options().terms == ("area", "wall_elements")
    sim = s.simulation()
    n_div = _run_checking_divisions(sim, 160)
    t = sim.tissue
    assert n_div >= 2 and n_div == t.n_cells - 164
    ctype = t.cell["cell_type"]
    assert int((ctype == 3).sum()) == 1 + n_div
    assert sorted(t.chem[ctype == 3, 0].tolist()) == [0.49] * n_div + [1.0]
    assert np.all(t.chem[ctype == 0, 0] == 0.0)
    stiff, _ = t.element_arrays()
    assert np.isfinite(stiff).sum() >= 2 * n_div and np.all(stiff[np.isfinite(stiff)] == 1.0)


# ---------------------------------------------------------------------- CellTypes
def test_cell_types_changes_nothing_and_colours_as_the_plugin():
    """CellTypes' housekeeping is empty: no growth, no division, types unchanged even past the
    division threshold; NChem 0; SetCellColor's RGB for types 0..9, nothing for others."""
    t = grid(4, 3, size=10.0)
    m = CellTypes()
    m.initial_conditions(t)
    assert t.chem.shape == (12, 0) and m.cell_chemicals == ()
    t.cell["cell_type"] = np.arange(12, dtype=np.int32)
    s = pack(t)
    a = jnp.full(s.graph.cell_mask.shape, 10.0 * t.base_area)
    hk = m.housekeeping(s, a, jnp.asarray(t.base_area))
    np.testing.assert_array_equal(np.asarray(hk.target_area), np.asarray(s.data.target_area))
    np.testing.assert_array_equal(np.asarray(hk.cell_type), np.asarray(s.data.cell_type))
    assert not np.asarray(hk.divide).any()
    # CellTypes.cpp SetCellColor, copied by hand
    cpp = {0: (255, 0, 0), 1: (0, 255, 0), 2: (0, 0, 255), 3: (255, 255, 0), 4: (255, 0, 255),
           5: (0, 255, 255), 6: (255, 100, 0), 7: (0, 255, 100), 8: (100, 255, 0),
           9: (100, 0, 255)}
    assert {i: cell_type_rgb(i) for i in range(10)} == cpp and len(CELL_TYPE_RGB) == 10
    assert cell_type_rgb(10) is None and cell_type_rgb(-1) is None
    col = cell_type_colours(t)
    assert col[6].tolist() == [255, 100, 0] and col[11].tolist() == [0, 0, 0]


@pytest.mark.slow
def test_cell_types_scene_keeps_the_files_types():
    """configs/cell_types.toml: VirtualLeaf's lateralRoot.xml relaxed for 10 steps; the types
    are the file's (163 type 0, cell 131 type 3), no cell divides, no chemicals."""
    from jaxleaf import run

    s = _load("cell_types")
    before = s.tissue.cell["cell_type"].copy()
    assert s.tissue.chem.shape == (164, 0)
    t = run(s, out=None, progress=False, render=False).tissue
    assert t.n_cells == 164
    np.testing.assert_array_equal(t.cell["cell_type"], before)
    assert np.nonzero(before == 3)[0].tolist() == [131]
    assert s.mechanics_options().terms == ("area", "wall_elements")
    stiff, base = t.element_arrays()
    assert not np.isfinite(stiff).any() and np.all(np.isfinite(base))


@pytest.mark.slow
def test_cell_types_on_wall_elements_moves_as_the_classic_springs():
    """CellTypes never divides, so no wall element ever gets a stiffness (VirtualLeaf's own
    runs of the file: none either, benchmarks/results/vl_cell_types.jsonl) and VirtualLeaf's
    per-corner rule takes the classic springs at every corner: the scene on ``wall_elements``
    and on ``wall_springs`` with one seed give the same tissue, move for move, and the types
    stay the file's."""
    from jaxleaf import run

    tissues = []
    for spring in ("wall_elements", "wall_springs"):
        rule = "virtualleaf_corner" if spring == "wall_elements" else "per_element"
        s = _load("cell_types", ["run.steps=3", "run.save_every=3", "effects.enabled="
                                 f'["area", "{spring}", "growth", "division", "yielding", '
                                 '"chemistry"]', f'mechanics.element_rule="{rule}"'])
        assert spring in s.mechanics_options().terms
        tissues.append(run(s, out=None, progress=False, render=False).tissue)
    a, b = tissues
    assert a.n_cells == b.n_cells == 164 and a.n_nodes == b.n_nodes
    assert [list(r) for r in a.cells] == [list(r) for r in b.cells]
    np.testing.assert_allclose(a.pos, b.pos, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(a.cell["cell_type"], b.cell["cell_type"])
    assert not np.isfinite(a.element_arrays()[0]).any()


# ---------------------------------------------------------------------- VirtualLeaf's own runs
def _records(name):
    path = REPO / "benchmarks" / "results" / name
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def test_virtualleafs_own_runs_follow_the_rules_the_scenes_claim():
    """benchmarks/vl_models.py's records of VirtualLeaf2021 running its plugins on
    lateralRoot.xml (3 seeds, enhanced mechanics) say what the scenes' descriptions and tests
    say of the plugins: LateralRoot's founder divides (9-10 times in 200 steps), every left
    daughter stops at 0.49 and the right one goes on at 1, one active tip at any time, no other
    cell divides; CellTypes switches no type and stiffens no wall element. jaxleaf's runs in
    the same files obey the same rules."""
    lat = [r for r in _records("vl_lateral_root.jsonl") if "error" not in r]
    vl = [r for r in lat if r["engine"] == "VirtualLeaf2021" and r["mechanics"] == "elements"]
    assert len({r["seed"] for r in vl}) >= 3
    for r in lat:
        assert r["founder_divisions"] >= 8 and r["other_divisions"] == 0, r["seed"]
        assert r["left_stops"] == r["founder_divisions"] and r["max_active"] == 1
        f = r["final"]
        assert f["founder_cells"] == 1 + r["founder_divisions"] == f["active"] + f["stopped"]
        assert f["stopped"] == f["stopped_c0_049"]
    ct = [r for r in _records("vl_cell_types.jsonl") if "error" not in r]
    assert {r["engine"] for r in ct} == {"VirtualLeaf2021", "jaxleaf"}
    for r in ct:
        assert r["type_switches"] == 0 and r["switches_any_step"] == 0
        assert all(s["stiff_elements"] == 0 and s["cells"] == 164 for s in r["series"])
        assert r["final"]["type0_cells"] == 163 and r["final"]["type3_cells"] == 1
