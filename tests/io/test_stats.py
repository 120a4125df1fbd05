"""Tissue statistics against hand-computed values."""

import math

import numpy as np
import pytest
from helpers import REPO

from jaxleaf.io.stats import convex_hull, format_stats, neighbour_counts, stats
from jaxleaf.tissue.construct import grid, hex_tissue, one_cell, rectangle
from jaxleaf.tissue.tissue import Tissue


def test_grid_3x3():
    s = stats(grid(3, 3, size=10.0))
    assert s["cells"] == 9 and s["nodes"] == 16
    # Only the centre cell is interior; it shares walls with 4 cells (diagonals meet at a node).
    assert s["interior_cells"] == 1 and s["margin_cells"] == 8
    assert s["mean_neighbours"] == 4.0
    assert s["neighbour_histogram"] == {4: 1}
    assert s["fraction_hexagons"] == 0.0
    assert s["tissue_area"] == pytest.approx(900.0)
    assert s["perimeter"] == pytest.approx(120.0)
    assert s["convexity"] == pytest.approx(1.0)
    assert s["isoperimetric_ratio"] == pytest.approx(4 * math.pi * 900 / 120**2)
    assert s["cell_area_cv"] == pytest.approx(0.0, abs=1e-12)
    assert s["mean_aspect_ratio"] == pytest.approx(1.0)
    assert s["mean_cell_area"] == pytest.approx(100.0)


def test_grid_subdivided_sides_same_stats():
    s = stats(grid(3, 3, size=10.0, sub=3))
    assert s["mean_neighbours"] == 4.0
    assert s["tissue_area"] == pytest.approx(900.0)
    assert s["convexity"] == pytest.approx(1.0)


def test_neighbour_counts_grid():
    nb = neighbour_counts(grid(3, 3))
    # corners 2, edge middles 3, centre 4 (cells numbered row by row)
    np.testing.assert_array_equal(nb, [2, 3, 2, 3, 4, 3, 2, 3, 2])


def test_hex_4x4():
    r = 10.0
    s = stats(hex_tissue(4, 4, radius=r))
    # Rows 1 and 2, columns 1 and 2 are interior: 4 cells with 6 neighbours each.
    assert s["interior_cells"] == 4
    assert s["neighbour_histogram"] == {6: 4}
    assert s["mean_neighbours"] == 6.0
    assert s["fraction_hexagons"] == 1.0
    assert s["tissue_area"] == pytest.approx(16 * 1.5 * math.sqrt(3) * r * r)
    assert s["mean_aspect_ratio"] == pytest.approx(1.0)
    assert s["cell_area_cv"] == pytest.approx(0.0, abs=1e-12)
    assert s["convexity"] < 1.0  # zig-zag outline


def test_single_hexagon_isoperimetric():
    s = stats(hex_tissue(1, 1, radius=2.0))
    assert s["isoperimetric_ratio"] == pytest.approx(math.pi * math.sqrt(3) / 6)
    assert s["convexity"] == pytest.approx(1.0)
    assert s["interior_cells"] == 0
    assert math.isnan(s["mean_neighbours"]) and s["neighbour_histogram"] == {}


def test_l_shape_convexity():
    # A 2x2 grid minus its top-right cell: area 300, hull area 400 - 50.
    t = grid(2, 2, size=10.0)
    rings = t.cells[:3]
    used = sorted({i for r in rings for i in r})
    m = {o: n for n, o in enumerate(used)}
    lt = Tissue(pos=t.pos[used], cells=[[m[i] for i in r] for r in rings])
    s = stats(lt)
    assert s["tissue_area"] == pytest.approx(300.0)
    assert s["convexity"] == pytest.approx(300.0 / 350.0)
    assert s["perimeter"] == pytest.approx(80.0)


def test_rectangle_aspect_ratio():
    s = stats(rectangle(20.0, 10.0, nx=4, ny=2))
    assert s["mean_aspect_ratio"] == pytest.approx(2.0)


def test_one_cell_regular_polygon():
    s = stats(one_cell(10, 10.0))
    assert s["mean_aspect_ratio"] == pytest.approx(1.0)
    per = 10 * 2 * 10 * math.sin(math.pi / 10)
    area = 0.5 * 10 * 100 * math.sin(2 * math.pi / 10)
    assert s["isoperimetric_ratio"] == pytest.approx(4 * math.pi * area / per**2)


def test_area_cv():
    t = grid(2, 1, size=10.0)
    t.pos[t.pos[:, 0] > 9] *= [2.0, 1.0]  # stretch the right cell: areas 100 and 200 + ...
    a = t.areas()
    s = stats(t)
    assert s["cell_area_cv"] == pytest.approx(np.std(a) / np.mean(a))
    assert s["cell_area_cv"] > 0


def test_convex_hull_square_with_inner_points():
    pts = np.array([[0, 0], [1, 0], [1, 1], [0, 1], [0.5, 0.5], [0.5, 0]])
    h = convex_hull(pts)
    assert len(h) == 4


def test_format_stats_lines():
    txt = format_stats(stats(hex_tissue(4, 4)))
    assert "mean_neighbours" in txt and "6: 4" in txt


# ----------------------------------------------------------------------------- Fig. 2 (slow)

CONFIGS = REPO / "configs"


def _grow(name, cells=200, seed=1):
    from jaxleaf.scene.runner import run
    from jaxleaf.scene.scene import load_scene

    res = run(load_scene(CONFIGS / f"{name}.toml", run={"max_cells": cells, "seed": seed}),
              progress=False)
    assert res.tissue.n_cells >= cells, f"{name} stopped at {res.tissue.n_cells} cells"
    return stats(res.tissue)


@pytest.fixture(scope="module")
def fig2a():
    return _grow("fig2a_stiff_margin")


@pytest.mark.slow
def test_fig2b_soft_margin_less_round_than_fig2a(fig2a):
    soft = _grow("fig2b_soft_margin")
    # Measured (seed 1, ~215 cells): convexity 0.98 vs 0.92, isoperimetric 0.93 vs 0.64.
    assert soft["convexity"] < fig2a["convexity"] - 0.02
    assert soft["isoperimetric_ratio"] < fig2a["isoperimetric_ratio"] - 0.1
    assert fig2a["convexity"] > 0.95 and fig2a["isoperimetric_ratio"] > 0.85  # round callus


@pytest.mark.slow
def test_fig2c_cells_elongate(fig2a):
    long = _grow("fig2c_elongation")
    # Measured (seed 1): mean aspect ratio 3.1 vs 1.4.
    assert long["mean_aspect_ratio"] > 1.5 * fig2a["mean_aspect_ratio"]


def test_polar_file_follows_the_most_loaded_membranes():
    """A hand-set PIN pattern on a 4x1 row: cells 0 -> 1 -> 2 carry most of their PIN on the
    wall to the next cell, cell 2 on a wall to the outside, where the file stops; cell 3 has no
    PIN (no polarity)."""
    from jaxleaf.io.stats import membrane_polarity, polar_file, source_polar_file
    from jaxleaf.models._base import set_chemicals
    from jaxleaf.tissue.tissue import WALL_SOURCE

    t = grid(4, 1, size=1.0)
    set_chemicals(t, ("auxin",), ("pin",))
    keys = t.topology.wall_keys

    def put(cell, other, amount):  # onto cell's membrane of its first wall facing other
        k = next(k for k in keys if (k[0], k[1]) in ((cell, other), (other, cell)))
        t.wall_state[k][0 if k[0] == cell else 1, 0] = amount

    put(0, 1, 2.0)
    put(1, 2, 3.0)
    put(1, 0, 1.0)
    put(2, -1, 5.0)
    put(2, 3, 0.5)
    towards, amount, total = membrane_polarity(t)
    assert towards.tolist() == [1, 2, -1, -1]
    assert amount[1] == 3.0 and total[1] == 4.0 and total[3] == 0.0
    assert polar_file(t, 0) == [0, 1, 2]
    assert polar_file(t, 3) == [3]
    assert source_polar_file(t) == []  # no source walls yet
    t.wall_type[next(k for k in keys if k[0] == 3 and k[1] == -1)] = WALL_SOURCE
    t.wall_type[next(k for k in keys if k[0] == 0 and k[1] == -1)] = WALL_SOURCE
    assert source_polar_file(t) == [0, 1, 2]  # the longer of the files from cells 0 and 3


def test_margin_depth_radial_positions_and_inner_share_by_hand():
    """The Fig. 5 statistics' helpers on cases with a known answer: depth along a chain of
    cells, the radius of a 3x3 grid's cells (centre 0, edge midpoints 1/m, corners sqrt(2)/m,
    m the margin cells' mean), and the inner share of an even and a central concentration."""
    from jaxleaf import grid
    from jaxleaf.io.stats import inner_share, margin_cells, margin_depth, radial_positions

    nb = [{1}, {0, 2}, {1, 3}, {2, 4}, {3}, set()]  # a chain and an unreachable cell
    margin = np.array([True, False, False, False, True, False])
    assert margin_depth(nb, margin).tolist() == [0, 1, 2, 1, 0, -1]
    t = grid(3, 3, 10.0)
    mc = margin_cells(t)
    rn = radial_positions(t, mc)
    m = (4 * 1 + 4 * math.sqrt(2)) / 8  # in units of the cell size
    centre = int(np.argmin(rn))
    assert rn[centre] == pytest.approx(0.0, abs=1e-12) and not mc[centre]
    want = sorted([1 / m] * 4 + [math.sqrt(2) / m] * 4)
    assert sorted(np.round(rn, 9))[1:] == pytest.approx(want)
    assert inner_share(np.ones(9), rn) == pytest.approx(1.0)  # even: the centre's share
    c = np.zeros(9)
    c[centre] = 1.0
    assert inner_share(c, rn) == pytest.approx(9.0)  # all of it in 1 of 9 cells
    assert np.isnan(inner_share(np.ones(9), rn, radius=0.0))
