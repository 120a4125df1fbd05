import gzip
import re
import warnings
from pathlib import Path

import numpy as np
import pytest
from helpers import CONFIGS, SHARED

from jaxleaf.io.leafml import LeafMLError, map_parameters, read_leafml, write_leafml
from jaxleaf.io.snapshot import tissue_diff
from jaxleaf.tissue.construct import grid, hex_tissue, random_tissue
from jaxleaf.tissue.tissue import WALL_SINK, WALL_SOURCE, Tissue


def _shared() -> Path | None:
    p = SHARED / "virtualleaf-leaves"
    return p if p.is_dir() else None


LEAVES = _shared()
FILES = sorted(LEAVES.glob("*.xml")) if LEAVES else []
needs_leaves = pytest.mark.skipif(LEAVES is None, reason="../shared/virtualleaf-leaves not found")


@needs_leaves
@pytest.mark.parametrize("f", FILES, ids=lambda f: f.name)
def test_real_file_loads_and_round_trips(tmp_path, f):
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the real files read without any complaint
        t, params = read_leafml(f, with_params=True)
    t.validate()
    assert np.all(t.areas() > 0)  # counter-clockwise, as stored
    known, unknown = map_parameters(params, source=f.name)
    assert unknown == [] and known["T"] > 0 and isinstance(known["D"], list)
    out = write_leafml(tmp_path / f.name, t, params)
    t2, params2 = read_leafml(out, with_params=True)
    assert tissue_diff(t, t2, atol=1e-9) == []
    assert params2 == params


@needs_leaves
def test_auxin_growth_contents():
    t = read_leafml(LEAVES / "auxin_growth.xml")
    assert (t.n_nodes, t.n_cells, t.n_chem, t.n_wall_chem) == (22, 4, 2, 2)
    assert t.base_area == 293.893 and t.time == 11660
    assert t.chem[0].tolist() == [0.251808, 0.481961]
    assert t.cell["target_area"][0] == 548.609 and t.cell["div_counter"][0] == 2
    # VirtualLeaf wall 4 has c1=2, c2=1: its transporters1 are cell 2's side, side 1 of (1, 2, 0).
    assert t.wall_state[(1, 2, 0)].tolist() == [[0, 0.254701], [0, 0.217027]]
    assert t.wall_type == {(0, -1, 0): WALL_SOURCE, (1, -1, 0): WALL_SOURCE,
                           (2, -1, 0): WALL_SOURCE, (3, -1, 0): WALL_SOURCE}
    area = {c: a for c, a in enumerate(t.areas())}
    assert abs(area[0] - 405.845) < 1e-3  # stored area ignored, recomputed, agrees


@needs_leaves
def test_gzip(tmp_path):
    src = LEAVES / "meinhardt_init.xml"
    gz = tmp_path / "m.xml"  # detected by magic bytes, not the name
    gz.write_bytes(gzip.compress(src.read_bytes()))
    assert tissue_diff(read_leafml(src), read_leafml(gz)) == []
    t = read_leafml(src)
    out = write_leafml(tmp_path / "w.xml.gz", t)
    assert out.read_bytes()[:2] == b"\x1f\x8b"
    assert tissue_diff(t, read_leafml(out)) == []


@needs_leaves
def test_known_parameters_mapping():
    _, params = read_leafml(LEAVES / "tutorial1_init.xml", with_params=True)
    params["my_new_knob"] = 3.0
    with pytest.warns(UserWarning, match="my_new_knob") as rec:
        known, unknown = map_parameters(params, source="tutorial1_init.xml")
    assert len(rec) == 1 and unknown == ["my_new_knob"]
    assert known["lambda_length"] == 100.0 and known["mc_stepsize"] == 0.4
    assert known["edge_rest_length"] == 3.09017 and known["rd_dt"] == 10.0
    assert known["nit"] == 100000 and isinstance(known["nit"], int)
    assert known["auxin_dependent_growth"] is True and len(known["initval"]) == 15


def _decorated(t: Tissue, seed=0) -> Tissue:
    rng = np.random.default_rng(seed)
    t.chem = rng.random((t.n_cells, 2))
    t.chem_names = ("c0", "c1")
    t.wall_chem_names = ("tr0", "tr1")
    t.cell["cell_type"] = rng.integers(0, 3, t.n_cells).astype(np.int32)
    t.cell["lambda_length"] = rng.random(t.n_cells)
    t.cell["growth_rate"] = rng.random(t.n_cells)  # a model field: kept as an extra attribute
    t.time = 12.5
    for i, k in enumerate(t.topology.wall_keys):
        t.wall_state[k] = rng.random((2, 2))
        if i % 4 == 1:
            t.wall_type[k] = WALL_SINK if k[1] >= 0 else WALL_SOURCE
    return t


@pytest.mark.parametrize("make", [lambda: grid(3, 1, sub=2), lambda: hex_tissue(3, 3),
                                  lambda: random_tissue(seed=5, n=16)])
def test_jaxleaf_tissue_round_trip(tmp_path, make):
    t = _decorated(make())
    t2 = read_leafml(write_leafml(tmp_path / "t.xml", t))
    assert t2.pos.tobytes() == t.pos.tobytes() and t2.cells == t.cells
    assert np.array_equal(t2.chem, t.chem) and t2.time == t.time
    assert np.array_equal(t2.wall_chem_array(), t.wall_chem_array())
    assert np.array_equal(t2.wall_type_array(), t.wall_type_array())
    for k in ("target_area", "target_length", "lambda_length", "cell_type", "growth_rate"):
        assert np.array_equal(t2.cell[k], t.cell[k]), k


def test_two_walls_between_same_pair(tmp_path):
    # In a 3 x 1 row the middle cell meets the outside twice: keys (1, -1, 0) and (1, -1, 1).
    t = _decorated(grid(3, 1))
    assert (1, -1, 1) in t.topology.wall_keys
    t2 = read_leafml(write_leafml(tmp_path / "t.xml", t))
    for k in ((1, -1, 0), (1, -1, 1)):
        assert np.array_equal(t2.wall_state[k], t.wall_state[k])


def test_clockwise_file_is_reversed(tmp_path):
    t = grid(2, 2)
    p = write_leafml(tmp_path / "t.xml", t)
    text = p.read_text()
    # Reverse every ring (and the boundary polygon): a clockwise file.
    import xml.etree.ElementTree as ET

    root = ET.fromstring(text)
    for c in root.find("cells"):
        nodes = c.findall("node")
        for n, m in zip(nodes, [x.get("n") for x in nodes][::-1]):
            n.set("n", m)
    cw = tmp_path / "cw.xml"
    cw.write_bytes(ET.tostring(root))
    with pytest.warns(UserWarning, match="clockwise"):
        t2 = read_leafml(cw)
    assert np.all(t2.areas() > 0)
    assert [sorted(r) for r in t2.cells] == [sorted(r) for r in t.cells]


# ------------------------------------------------------------------------------------ bad files
# Two unit squares side by side: 0-1-4-5 and 1-2-3-4.
GOOD = """<?xml version="1.0"?>
<leaf simtime="0"><parameter><par name="T" val="1"/></parameter>
<nodes n="6" target_length="1">
<node x="0" y="0" fixed="false" boundary="true" sam="false"/>
<node x="1" y="0" fixed="false" boundary="true" sam="false"/>
<node x="2" y="0" fixed="false" boundary="true" sam="false"/>
<node x="2" y="1" fixed="false" boundary="true" sam="false"/>
<node x="1" y="1" fixed="false" boundary="true" sam="false"/>
<node x="NODE5X" y="1" fixed="false" boundary="true" sam="false"/>
</nodes>
<cells n="2" base_area="1" nchem="1">
<cell index="0" target_area="1" target_length="0" lambda_celllength="0" cell_type="0">
<node n="0"/><node n="1"/><node n="4"/><node n="CELL0NODE"/><wall w="0"/><wall w="CELLWALL"/>
<chem n="1"><val v="0.5"/></chem></cell>
<cell index="1" target_area="1" target_length="0" lambda_celllength="0" cell_type="0">
<node n="1"/><node n="2"/><node n="3"/><node n="4"/><wall w="0"/><wall w="2"/>
<chem n="1"><val v="0.25"/></chem></cell>
<boundary_polygon index="-1"><node n="0"/><node n="1"/><node n="2"/><node n="3"/><node n="4"/>
<node n="5"/></boundary_polygon>
</cells>
<walls n="3">
<wall index="0" c1="1" c2="0" n1="4" n2="1" wall_type="WTYPE">
<transporters1><val v="1"/></transporters1><transporters2><val v="2"/></transporters2></wall>
<wall index="1" c1="0" c2="WALLC2" n1="4" n2="1" wall_type="normal"/>
<wall index="2" c1="1" c2="-1" n1="1" n2="4" wall_type="normal"/>
</walls></leaf>
"""
OK = dict(NODE5X="0", CELL0NODE="5", CELLWALL="1", WTYPE="normal", WALLC2="-1")


def _write(tmp_path, **over):
    text = GOOD
    for k, v in {**OK, **over}.items():
        text = text.replace(k, v)
    p = tmp_path / "bad.xml"
    p.write_text(text)
    return p


def test_small_good_file(tmp_path):
    t = read_leafml(_write(tmp_path))
    # File wall 0 is c1=1, c2=0: its transporters1 (1.0) belong to cell 1 = side 1 of key (0, 1, 0).
    assert t.wall_state[(0, 1, 0)].tolist() == [[2.0], [1.0]]
    assert t.chem[:, 0].tolist() == [0.5, 0.25]


@pytest.mark.parametrize(
    "over, match",
    [
        (dict(CELL0NODE="999"),
         r"bad\.xml: cell 0 refers to node 999, which does not exist \(0\.\.5\)"),
        (dict(NODE5X="abc"), r"bad\.xml: node 5: x='abc' is not a number"),
        (dict(WALLC2="7"), r"wall 1 refers to cell 7, which does not exist"),
        (dict(CELLWALL="42"), r"cell 0 refers to wall 42, which does not exist"),
        (dict(WTYPE="aux_drain"), r"wall 0: wall_type='aux_drain'"),
        (dict(NODE5X="1.5"), r"cell 0 is not a simple polygon"),  # bow-tie
        (dict(NODE5X="0\"/><broken"), r"malformed XML"),
        (dict(CELL0NODE="3"), r"bad\.xml: "),  # cells overlap: a tissue error, named
    ],
)
def test_bad_files(tmp_path, over, match):
    with pytest.raises(LeafMLError, match=match):
        read_leafml(_write(tmp_path, **over))


def test_bad_structure(tmp_path):
    p = tmp_path / "x.xml"
    p.write_text("<leaf><cells/></leaf>")
    with pytest.raises(LeafMLError, match=r"x\.xml: no <nodes> element"):
        read_leafml(p)
    p.write_text("<svg/>")
    with pytest.raises(LeafMLError, match="not <leaf>"):
        read_leafml(p)
    p.write_bytes(b"\x1f\x8b\x08\x00garbage")
    with pytest.raises(LeafMLError, match="gzip"):
        read_leafml(p)
    with pytest.raises(LeafMLError, match="cannot read"):
        read_leafml(tmp_path / "missing.xml")


def test_wall_without_counterpart(tmp_path):
    text = _write(tmp_path).read_text().replace(
        "</walls>", '<wall index="3" c1="0" c2="-1" n1="5" n2="0" wall_type="normal"/></walls>')
    p = tmp_path / "extra.xml"
    p.write_text(text)
    with pytest.raises(LeafMLError, match="wall"):
        read_leafml(p)
    # A wall between cells that do not touch has no counterpart either.
    t = grid(3, 1)
    q = write_leafml(tmp_path / "g.xml", t)
    q.write_text(q.read_text().replace(
        "</walls>", '<wall index="99" c1="0" c2="2" n1="0" n2="1" wall_type="normal"/></walls>'))
    with pytest.raises(LeafMLError, match=r"wall 99 \(between cell 0 and cell 2"):
        read_leafml(q)


def test_name_chemicals_reads_the_files_values_in_the_models_order():
    """LeafML names no chemicals: name_chemicals gives a file's ``c0..`` / ``tr0..`` a model's
    names when the counts fit; all-zero transporters go when the model has none (VirtualLeaf
    stores one per chemical on every wall); non-zero ones, or other counts, are errors."""
    from jaxleaf.io.leafml import name_chemicals

    src = CONFIGS / "leaves" / "meinhardt_init.xml.gz"
    t = read_leafml(src)
    assert t.chem_names == ("c0", "c1", "c2", "c3") and t.wall_chem_names == ("tr0", "tr1",
                                                                                "tr2", "tr3")
    chem = t.chem.copy()
    with pytest.raises(LeafMLError, match="3 cell chemicals per cell, the model needs 4"):
        name_chemicals(_with_names(t.copy(), 3), ("Y", "A", "H", "S"), ())
    bad = t.copy()
    key = next(iter(bad.wall_state))
    bad.wall_state[key] = bad.wall_state[key] + 0.5
    with pytest.raises(LeafMLError, match=re.escape(f"wall {key} carries non-zero")):
        name_chemicals(bad, ("Y", "A", "H", "S"), ())
    with pytest.raises(LeafMLError, match="4 transporters per wall side, the model needs 1"):
        name_chemicals(t.copy(), ("Y", "A", "H", "S"), ("P",))
    name_chemicals(t, ("Y", "A", "H", "S"), ())
    assert t.chem_names == ("Y", "A", "H", "S") and t.wall_chem_names == ()
    assert t.wall_state == {} and np.array_equal(t.chem, chem)
    t.validate()
    name_chemicals(t, ("u", "v", "w", "x"), ())  # already named: left alone
    assert t.chem_names == ("Y", "A", "H", "S")


def _with_names(t, n):
    """``t`` cut to its first ``n`` chemicals, named as the reader names them."""
    t.chem = t.chem[:, :n].copy()
    t.chem_names = tuple(f"c{i}" for i in range(n))
    return t
