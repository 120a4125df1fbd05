"""Pictures: colouring quantities, wall-side transporter lines, frames and movies."""

import numpy as np
import pytest
from matplotlib.path import Path as MplPath
from PIL import Image

from jaxleaf.io.render import (
    _wall_segments,
    cell_values,
    check_quantity,
    render,
    render_frames,
    write_movie,
)
from jaxleaf.tissue.construct import grid, hex_tissue


def pin_tissue():
    t = grid(3, 3, size=10.0, sub=2)
    t.chem_names = ("auxin",)
    t.chem = np.linspace(0, 1, t.n_cells)[:, None]
    t.wall_chem_names = ("PIN",)
    for w, k in enumerate(t.topology.wall_keys):
        t.wall_state[k] = np.array([[w % 3], [0.5]], float)
    return t


@pytest.mark.parametrize("q", ["area", "neighbours", "aspect_ratio", "margin", "none",
                               "cell_type", "target_area"])
def test_render_builtin_quantities(tmp_path, q):
    t = hex_tissue(3, 3)
    p = render(t, color_by=q, path=tmp_path / f"{q}.png", dpi=50)
    im = Image.open(p)
    assert im.size == (300, 300)


def test_render_returns_figure_without_path():
    fig = render(grid(2, 2))
    assert fig.axes and fig.axes[0].collections


def test_render_chemical_and_walls(tmp_path):
    t = pin_tissue()
    p = render(t, color_by="auxin", walls_by="PIN", path=tmp_path / "pin.png", dpi=60)
    assert Image.open(p).size == (360, 360)
    fig = render(t, color_by="auxin", walls_by="PIN")
    lines = [c for c in fig.axes[0].collections if type(c).__name__ == "LineCollection"]
    assert len(lines) == 1
    # zero amounts are not drawn; widths grow with the amount
    widths = lines[0].get_linewidths()
    assert len(widths) > 0 and max(widths) > min(widths)


def test_wall_lines_lie_inside_their_cell():
    t = pin_tissue()
    seg, amt = _wall_segments(t, "PIN")
    topo = t.topology
    assert seg.shape == (len(topo.he_node), 2, 2) and amt.shape == (len(topo.he_node),)
    polys = t.polygons()
    for h in range(len(topo.he_node)):
        path = MplPath(polys[topo.he_cell[h]])
        assert path.contains_points(seg[h]).all()
    # amounts per side: side 0 has w % 3, side 1 has 0.5
    side1 = topo.he_side == 1
    np.testing.assert_allclose(amt[side1], 0.5)


def test_cell_values():
    t = pin_tissue()
    np.testing.assert_allclose(cell_values(t, "area"), 100.0)
    np.testing.assert_allclose(cell_values(t, "auxin"), t.chem[:, 0])
    assert cell_values(t, "neighbours")[4] == 4


def test_unknown_quantity_message():
    t = pin_tissue()
    with pytest.raises(ValueError, match="did you mean 'auxin'"):
        check_quantity(t, "auxn")
    with pytest.raises(ValueError, match="unknown wall chemical 'PIM'; did you mean 'PIN'"):
        check_quantity(t, "PIM", "wall")
    with pytest.raises(ValueError):
        render(t, color_by="nope")


def test_frames_share_size_and_movie(tmp_path):
    a, b = grid(2, 2), grid(3, 3)
    b.step = 5
    pngs = render_frames([a, b], tmp_path / "pics", color_by="area", dpi=40)
    assert [p.name for p in pngs] == ["000000.png", "000005.png"]
    sizes = {Image.open(p).size for p in pngs}
    assert len(sizes) == 1
    movies = write_movie(pngs, tmp_path / "movie", fps=5)
    gif = Image.open(movies[0])
    assert movies[0].suffix == ".gif" and gif.n_frames == 2


def test_walls_by_any_case_and_colour_range_options(tmp_path):
    """``PIN`` and ``pin`` name the same transporter; the colour scale's ends: vmin/vmax, a
    quantile cap, log (positive values only; others grey), per frame or over the run."""
    from jaxleaf.io.render import check_scale, color_range, resolve_wall_name

    t = pin_tissue()  # its transporter is "PIN"
    assert resolve_wall_name(t, "pin") == resolve_wall_name(t, "PIN") == "PIN"
    a, b = _wall_segments(t, "pin"), _wall_segments(t, "PIN")
    assert np.array_equal(a[1], b[1])
    with pytest.raises(ValueError, match="unknown wall chemical 'pn'"):
        resolve_wall_name(t, "pn")
    v = np.array([0.0, 1.0, 2.0, 3.0, 100.0])
    assert color_range([v]) == (0.0, 100.0)
    assert color_range([v], vmin=1.0, vmax=5.0) == (1.0, 5.0)
    assert color_range([v], quantile=0.75) == (0.0, 3.0)
    assert color_range([v], scale="log") == (1.0, 100.0)  # 0 has no place on a log scale
    assert color_range([v[:2], v[2:]]) == color_range([v])  # a run: over all frames
    with pytest.raises(ValueError, match="vmin > 0"):
        color_range([v], scale="log", vmin=0.0)
    for bad, msg in ((("viridsi",), "did you mean 'viridis'"), (("viridis", "lin"), "scale"),
                     (("viridis", "log", "", -1.0), "vmin > 0")):
        with pytest.raises(ValueError, match=msg):
            check_scale(*bad)
    # log: the zero cell grey, the others on the map
    t.chem = np.array([0.0, 1e-3, 1e-2, 1e-1, 1.0, 1.0, 1.0, 1.0, 1.0])[:, None]
    fig = render(t, color_by="auxin", scale="log", cmap="magma")
    faces = fig.axes[0].collections[0].get_facecolors()
    assert np.allclose(faces[0][:3], 0.75) and not np.allclose(faces[1][:3], 0.75)
    assert "(log)" in fig.axes[0].get_title()
    # per frame: each picture its own range; over the run: one
    u = pin_tissue()
    u.chem, u.step = u.chem * 10, 1
    p1 = render_frames([t, u], tmp_path / "run", color_by="auxin", dpi=30)
    p2 = render_frames([t, u], tmp_path / "frame", color_by="auxin", dpi=30, per_frame=True)
    assert len(p1) == len(p2) == 2
    assert Image.open(p1[0]).tobytes() != Image.open(p2[0]).tobytes()
