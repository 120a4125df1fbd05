import csv
import xml.etree.ElementTree as ET

import meshio
import numpy as np
import pytest

from jaxleaf.io.export import (
    cell_shape,
    cell_table,
    wall_table,
    write_cell_csv,
    write_pvd,
    write_vtu,
    write_wall_csv,
    write_wall_vtu,
)
from jaxleaf.tissue.construct import grid, hex_tissue, one_cell, random_tissue
from jaxleaf.tissue.tissue import WALL_SOURCE, Tissue, junction_nodes


def _tissue() -> Tissue:
    """Mixed polygon sizes (squares split into 4..8 nodes), two chemicals, transporters."""
    t = grid(3, 2, sub=2)
    # Merge-free way to get mixed ring sizes: add a yielding-like node on one internal edge.
    a, b = t.cells[0][2], t.cells[0][3]
    t.pos = np.vstack([t.pos, (t.pos[a] + t.pos[b]) / 2])
    new = t.n_nodes - 1
    for r in t.cells:
        for i in range(len(r)):
            if {r[i], r[(i + 1) % len(r)]} == {a, b}:
                r.insert(i + 1, new)
                break
    t = Tissue(pos=t.pos, cells=t.cells, chem=np.arange(12.0).reshape(6, 2),
               chem_names=("auxin", "area"), wall_chem_names=("pin",),
               cell={"cell_type": np.arange(6, dtype=np.int32) % 2})
    for i, k in enumerate(t.topology.wall_keys):
        t.wall_state[k] = np.array([[i], [10.0 + i]])
    t.wall_type[t.topology.wall_keys[-1]] = WALL_SOURCE
    t.validate()
    return t


def test_vtu_cells(tmp_path):
    t = _tissue()
    assert len({len(r) for r in t.cells}) > 1
    m = meshio.read(write_vtu(tmp_path / "c.vtu", t))
    assert len(m.points) == t.n_nodes and np.array_equal(m.points[:, :2], t.pos)
    assert all(b.type == "polygon" for b in m.cells)
    idx = np.concatenate(m.cell_data["cell_index"])
    assert sorted(idx.tolist()) == list(range(t.n_cells))
    conn = [row.tolist() for b in m.cells for row in b.data]
    assert [conn[list(idx).index(c)] for c in range(t.n_cells)] == t.cells
    order = np.argsort(idx)
    get = lambda k: np.concatenate(m.cell_data[k])[order]  # noqa: E731
    assert np.allclose(get("area"), t.areas())
    assert np.array_equal(get("auxin"), t.chem[:, 0])
    assert np.array_equal(get("chem_area"), t.chem[:, 1])  # collides with geometry's "area"
    assert np.array_equal(get("cell_type"), t.cell["cell_type"])
    assert np.array_equal(get("target_area"), t.cell["target_area"])
    assert np.array_equal(m.point_data["node_boundary"].astype(bool), t.topology.node_boundary)


def test_vtu_walls(tmp_path):
    t = _tissue()
    m = meshio.read(write_wall_vtu(tmp_path / "w.vtu", t))
    topo = t.topology
    n_elements = int(np.sum(topo.he_side == 0))
    assert len(m.points) == t.n_nodes and m.cells[0].type == "line"
    assert len(m.cells[0].data) == n_elements
    w = m.cell_data["wall"][0]
    assert sorted(set(w.tolist())) == list(range(len(topo.wall_keys)))
    assert np.array_equal(m.cell_data["pin_1"][0], t.wall_chem_array()[w, 0, 0])
    assert np.array_equal(m.cell_data["pin_2"][0], t.wall_chem_array()[w, 1, 0])
    assert np.array_equal(m.cell_data["wall_type"][0], t.wall_type_array()[w])


def test_vtu_and_table_keep_walls_split_at_a_break(tmp_path):
    """A wall cut by a wall break (VirtualLeaf's walls meeting at a node) is two walls in the
    VTU and in the wall table, with their own transporters."""
    t = _tissue()
    n_walls = len(t.topology.wall_keys)
    margin_mid = [n for n in t.topology.outline.tolist()
                  if not junction_nodes(t.topology, t.n_nodes)[n]]
    t.wall_break[margin_mid[0]] = True
    t.touch()
    topo = t.topology
    assert len(topo.wall_keys) == n_walls + 1
    for i, k in enumerate(topo.wall_keys):
        t.wall_state[k] = np.array([[i], [10.0 + i]])
    m = meshio.read(write_wall_vtu(tmp_path / "w.vtu", t))
    w = m.cell_data["wall"][0]
    assert sorted(set(w.tolist())) == list(range(n_walls + 1))
    assert np.array_equal(m.cell_data["pin_1"][0], np.asarray(w, float))
    rows = wall_table(t)
    split = [r for r in rows if margin_mid[0] in (r["n1"], r["n2"])]
    assert len(split) == 2 and split[0]["c1"] == split[1]["c1"] and split[0]["c2"] == -1
    assert {split[0]["k"], split[1]["k"]} == {0, 1}


def test_cell_table_values(tmp_path):
    t = random_tissue(seed=2, n=9)
    t.chem = np.random.default_rng(0).random((t.n_cells, 1))
    t.chem_names = ("morphogen",)
    rows = cell_table(t)
    assert len(rows) == t.n_cells
    for c, r in enumerate(rows):
        p = t.pos[t.cells[c]]
        assert r["area"] == pytest.approx(t.areas()[c])
        # Centroid and second moments by brute force: fan triangulation from vertex 0.
        A, S, M = 0.0, np.zeros(2), np.zeros((2, 2))
        for i in range(1, len(p) - 1):
            tri = p[[0, i, i + 1]]
            u, v = tri[1] - tri[0], tri[2] - tri[0]
            a = 0.5 * (u[0] * v[1] - u[1] * v[0])
            g = tri.mean(0)
            A += a
            S += a * g
            d = tri - g
            M += a * (np.outer(g, g) + d.T @ d / 12)  # integral of x x^T over the triangle
        cen = S / A
        I = M - A * np.outer(cen, cen)  # noqa: E741
        lmin, lmax = np.linalg.eigvalsh(I)
        assert (r["centroid_x"], r["centroid_y"]) == pytest.approx(tuple(cen))
        assert r["length"] == pytest.approx(4 * np.sqrt(lmax / A))
        assert r["aspect_ratio"] == pytest.approx(np.sqrt(lmax / lmin))
        assert r["morphogen"] == t.chem[c, 0] and r["target_area"] == t.cell["target_area"][c]
    out = write_cell_csv(tmp_path / "c.csv", t)
    with open(out) as f:
        back = list(csv.DictReader(f))
    assert len(back) == t.n_cells
    assert [float(b["area"]) for b in back] == [r["area"] for r in rows]  # exact text round trip
    assert list(back[0])[:8] == ["index", "centroid_x", "centroid_y", "area", "length",
                                 "aspect_ratio", "cell_type", "target_area"]


def test_ellipse_length_and_circle_aspect():
    k = 400
    a, b = 10.0, 4.0
    s = np.linspace(0, 2 * np.pi, k, endpoint=False)
    t = Tissue(pos=np.column_stack([a * np.cos(s), b * np.sin(s)]), cells=[list(range(k))])
    g = cell_shape(t)
    assert g["length"][0] == pytest.approx(2 * a, rel=1e-3)
    assert g["aspect_ratio"][0] == pytest.approx(a / b, rel=1e-3)
    assert cell_shape(one_cell(n=64))["aspect_ratio"][0] == pytest.approx(1.0)


def test_wall_table(tmp_path):
    t = _tissue()
    rows = wall_table(t)
    topo = t.topology
    assert len(rows) == len(topo.wall_keys)
    total_internal = sum(r["length"] for r in rows if r["c2"] >= 0)
    seg = np.linalg.norm(t.pos[topo.he_next] - t.pos[topo.he_node], axis=1)
    assert total_internal == pytest.approx(seg[topo.he_twin >= 0].sum() / 2)
    margin = sum(r["length"] for r in rows if r["c2"] < 0)
    assert margin == pytest.approx(seg[topo.he_twin < 0].sum())
    for w, r in enumerate(rows):
        assert (r["c1"], r["c2"], r["k"]) == topo.wall_keys[w]
        assert (r["pin_1"], r["pin_2"]) == (w, 10.0 + w)
    assert rows[-1]["wall_type"] == "aux_source" and rows[0]["wall_type"] == "normal"
    with open(write_wall_csv(tmp_path / "w.csv", t)) as f:
        back = list(csv.DictReader(f))
    assert len(back) == len(rows) and "pin_1" in back[0] and "pin_2" in back[0]
    assert float(back[3]["length"]) == rows[3]["length"]


def test_pvd(tmp_path):
    files = []
    for i, t in enumerate((grid(2, 2), hex_tissue(2, 2))):
        (tmp_path / "out").mkdir(exist_ok=True)
        files.append((0.5 * i, write_vtu(tmp_path / "out" / f"c{i}.vtu", t)))
        files.append((0.5 * i, write_wall_vtu(tmp_path / "out" / f"w{i}.vtu", t)))
    p = write_pvd(tmp_path / "run.pvd", files)
    root = ET.parse(p).getroot()
    ds = root.find("Collection").findall("DataSet")
    assert root.get("type") == "Collection" and len(ds) == 4
    assert [d.get("file") for d in ds] == ["out/c0.vtu", "out/w0.vtu", "out/c1.vtu", "out/w1.vtu"]
    assert [d.get("part") for d in ds] == ["0", "1", "0", "1"]
    assert [float(d.get("timestep")) for d in ds] == [0.0, 0.0, 0.5, 0.5]
    for d in ds:
        assert len(meshio.read(tmp_path / d.get("file")).points) > 0
