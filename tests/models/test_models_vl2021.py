"""VirtualLeaf2021's LateralRoot and CellTypes plugins (src/Models/LateralRoot/lateralRoot.cpp,
src/Models/CellTypes/CellTypes.cpp) against the C++ rules, on hand-made tissues and on
VirtualLeaf's own lateralRoot.xml (configs/lateral_root.toml, configs/cell_types.toml)."""

from __future__ import annotations

import warnings

import jax.numpy as jnp
import numpy as np
import pytest
from helpers import CONFIGS

from jaxleaf import MechParams, grid, pack
from jaxleaf.chemistry.solver import Chemistry
from jaxleaf.mechanics.simulate import MechanicsOptions, Simulation
from jaxleaf.mechanics.topology import divide_cell
from jaxleaf.models import CellTypes, LateralRoot, get_model
from jaxleaf.models._base import set_chemicals
from jaxleaf.models.cell_types import CELL_TYPE_RGB, cell_type_colours, cell_type_rgb
from jaxleaf.models.lateral_root import _centroid, lateral_root_colour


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


def _founder_run(steps):
    """A 3 x 3 grid with an active founder in the middle (c0 = 0, VirtualLeaf's value of a cell
    without <chem>), growing fast enough to divide every few steps."""
    t = grid(3, 3, size=10.0, sub=2)
    m = LateralRoot(cell_expansion_rate=60.0)
    chem = Chemistry(m, rd_dt=1.0, convention="virtualleaf")
    chem.initial_conditions(t)
    t.cell["cell_type"][4] = 3
    ta0 = t.cell["target_area"].copy()
    sim = Simulation(t, params=MechParams(mc_stepsize=1.0),
                     mechanics=MechanicsOptions(criterion="fixed", max_sweeps=15),
                     housekeeping=chem.housekeeping, chemistry=chem, seed=0)
    recs = sim.run(steps)
    return t, ta0, recs


@pytest.mark.slow
def test_lateral_root_founder_divides_into_a_file_with_one_active_tip():
    """What the model is for: only the founder lineage divides; after every division exactly one
    type-3 cell is active (c0 = 1) and the others are stopped at 0.49; passive cells keep their
    target areas."""
    t, ta0, recs = _founder_run(40)
    n_div = t.n_cells - 9
    assert n_div >= 3
    ctype = t.cell["cell_type"]
    assert int((ctype == 3).sum()) == 1 + n_div
    c0 = t.chem[ctype == 3, 0]
    assert sorted(c0.tolist()) == [0.49] * n_div + [1.0]
    np.testing.assert_array_equal(t.cell["target_area"][:9][ctype[:9] == 0], ta0[ctype[:9] == 0])
    assert np.all(t.chem[ctype == 0, 0] == 0.0)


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
    """VirtualLeaf's file, 160 steps: the founder (area 269, A_T += 20 per step) divides past
    2 * 279.17 and its lineage is one active tip cell and stopped (0.49) cells; nothing else
    divides."""
    from jaxleaf import run

    r = run(_load("lateral_root", ["run.steps=160", "run.save_every=160"]), out=None,
            progress=False, render=False)
    t = r.tissue
    n_div = t.n_cells - 164
    assert n_div >= 2
    ctype = t.cell["cell_type"]
    assert int((ctype == 3).sum()) == 1 + n_div
    assert sorted(t.chem[ctype == 3, 0].tolist()) == [0.49] * n_div + [1.0]
    assert np.all(t.chem[ctype == 0, 0] == 0.0)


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
