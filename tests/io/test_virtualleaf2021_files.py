"""Every leaf file of VirtualLeaf2021 (tests/data/virtualleaf2021, origins in its README) reads,
validates and round-trips through jaxleaf's LeafML writer and reader; the few that cannot be read
are refused with one line saying why."""

import gzip
import re
import warnings
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest
from helpers import DATA as TEST_DATA

from jaxleaf.io.leafml import LeafMLError, read_leafml, write_leafml
from jaxleaf.tissue.tissue import junction_nodes

DATA = TEST_DATA / "virtualleaf2021"
FILES = sorted(DATA.glob("*.xml.gz"))

#: Files jaxleaf refuses, with the line it gives (the reasons are in the README there).
REFUSED = {
    # not well-formed XML: a self-closed <walls n="4"/> then </walls>, or <walls n="0"> unclosed
    "exp.xml.gz": r"malformed XML \(mismatched tag: line 229",
    "onsie.xml.gz": r"malformed XML \(mismatched tag: line 208",
    "vein_growth.xml.gz": r"malformed XML \(mismatched tag: line 224",
    "vein_growth_new.xml.gz": r"malformed XML \(mismatched tag: line 224",
    # cell 0 holds the concentrations "NAN"
    "procambium.xml.gz": r"cell 0 chem value 2: v='NAN' is not finite",
    # two cells overlap: the outline crosses itself
    "procambium_07.xml.gz": r"the outline is not simple",
    "procambium_08.xml.gz": r"the outline is not simple",
    "procambium_09.xml.gz": r"the outline is not simple",
    "procambium_1.xml.gz": r"the outline is not simple",
    # svg_to_vl's template (readsvg.py -t template.xml fills in the tissue): no nodes, no cells
    "svg_to_vl_template.xml.gz": r"<nodes> holds no <node>",
}
#: The big ones (1200-2600 nodes, 2-20 s each) run in the slow tier; tutorial3_init.xml (the
#: same 293-cell leaf as auxin, myAuxin, tutorial4_init and Models_Tutorial3/4) stays in the
#: default tier for them.
BIG = {"grid.xml.gz", "auxin.xml.gz", "myAuxin.xml.gz", "myleaf.xml.gz", "tutorial4_init.xml.gz",
       "Models_Tutorial3_tutorial3_init.xml.gz", "Models_Tutorial4_tutorial4_init.xml.gz"}


def _params(f):
    return pytest.param(f, id=f.name, marks=[pytest.mark.slow] if f.name in BIG else [])


def test_the_files_are_there():
    assert len(FILES) == 39
    assert set(REFUSED) <= {f.name for f in FILES}


def _file_walls(f: Path) -> list:
    root = ET.fromstring(gzip.decompress(f.read_bytes()))
    if root.tag.startswith("{"):
        for el in root.iter():
            el.tag = el.tag.split("}", 1)[1]
    walls = root.find("walls")
    return [] if walls is None else [
        (int(w.get("c1")), int(w.get("c2")), int(w.get("n1")), int(w.get("n2")))
        for w in walls.findall("wall")]


@pytest.mark.parametrize("f", [_params(f) for f in FILES if f.name not in REFUSED])
def test_file_reads_validates_and_round_trips(tmp_path, f):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # some files warn (clockwise rings, stale wall refs)
        t, params = read_leafml(f, with_params=True)
    t.validate()
    topo = t.topology
    # Every wall of the file is one jaxleaf wall, with the file's end nodes.
    ends = {(min(c1, c2) if min(c1, c2) >= 0 else max(c1, c2), max(c1, c2)
             if min(c1, c2) >= 0 else -1, frozenset((n1, n2)))
            for c1, c2, n1, n2 in _file_walls(f)}
    ours = {(k[0], k[1], frozenset(topo.wall_nodes[w].tolist()))
            for w, k in enumerate(topo.wall_keys)}
    assert ends <= ours
    # Breaks sit only where no junction ends the walls anyway.
    assert not np.any(t.wall_break & junction_nodes(topo, t.n_nodes))

    out = write_leafml(tmp_path / f.name, t, params)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # jaxleaf's own files read without any complaint
        u, params2 = read_leafml(out, with_params=True)
    u.validate()
    U = u.topology
    assert np.array_equal(t.pos, u.pos) and t.cells == u.cells
    assert np.array_equal(t.node_fixed, u.node_fixed) and np.array_equal(t.node_sam, u.node_sam)
    assert np.array_equal(t.wall_break, u.wall_break)
    assert topo.wall_keys == U.wall_keys and np.array_equal(topo.wall_nodes, U.wall_nodes)
    # Transporters and types per wall (a wall missing from the file has none: zeros).
    assert t.wall_chem_names == u.wall_chem_names
    assert np.array_equal(t.wall_chem_array(), u.wall_chem_array())
    assert np.array_equal(t.wall_type_array(), u.wall_type_array())
    assert t.chem_names == u.chem_names and np.array_equal(t.chem, u.chem)
    assert set(t.cell) == set(u.cell)
    for k in t.cell:
        assert np.array_equal(t.cell[k], u.cell[k]), k
    assert np.array_equal(np.asarray(t.element_arrays()), np.asarray(u.element_arrays()),
                          equal_nan=True)
    assert (t.base_area, t.time) == (u.base_area, u.time)
    assert params2 == params


@pytest.mark.parametrize("f", [f for f in FILES if f.name in REFUSED], ids=lambda f: f.name)
def test_file_refused_with_one_line(f):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with pytest.raises(LeafMLError) as e:
            read_leafml(f)
    msg = str(e.value)
    assert "\n" not in msg and msg.startswith(str(f))
    assert re.search(REFUSED[f.name], msg), msg


def test_walls_meeting_at_a_node_are_kept():
    """pathogen_infection.xml: walls 12 (nodes 19-137) and 108 (137-20) both lie between cells 3
    and 42; node 137 is no junction, so jaxleaf keeps them apart with a break there."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        t = read_leafml(DATA / "pathogen_infection.xml.gz")
    topo = t.topology
    pair = [(k, set(topo.wall_nodes[w].tolist())) for w, k in enumerate(topo.wall_keys)
            if k[:2] == (3, 42)]
    assert sorted(map(sorted, (n for _, n in pair))) == [[19, 137], [20, 137]]
    assert t.wall_break[137] and not junction_nodes(topo, t.n_nodes)[137]
    # Without the break the two would be one wall (what jaxleaf refused before).
    t.wall_break[:] = False
    t.touch()
    assert sum(k[:2] == (3, 42) for k in t.topology.wall_keys) == 1


@pytest.mark.parametrize("name", ["area_proof.xml.gz", "stiffness.xml.gz",
                                  "tissue_layout_infect.xml.gz", "pathogen_infection.xml.gz"])
def test_each_file_wall_keeps_its_own_transporters_and_type(name):
    """Files whose walls meet at nodes that are no junctions (area_proof.xml gives each margin
    element of its lone cell its own wall): every file wall's transporters and type land on the
    one jaxleaf wall with its cell pair and end nodes, sides as the file's c1/c2 say."""
    f = DATA / name
    root = ET.fromstring(gzip.decompress(f.read_bytes()))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        t = read_leafml(f)
    topo = t.topology
    index = {(k[0], k[1], frozenset(topo.wall_nodes[w].tolist())): k
             for w, k in enumerate(topo.wall_keys)}
    types = {"normal": 0, "aux_source": 1, "aux_sink": 2}
    n_checked = 0
    for w in root.find("walls").findall("wall"):
        c1, c2, n1, n2 = (int(w.get(a)) for a in ("c1", "c2", "n1", "n2"))
        pair = (min(c1, c2), max(c1, c2)) if min(c1, c2) >= 0 else (max(c1, c2), -1)
        key = index[(*pair, frozenset((n1, n2)))]
        tr = [[float(v.get("v")) for v in w.find(tag).findall("val")] if w.find(tag) is not None
              else [] for tag in ("transporters1", "transporters2")]
        got = t.wall_state.get(key, np.zeros((2, t.n_wall_chem)))
        side1 = 0 if c1 == key[0] else 1
        assert got[side1, : len(tr[0])].tolist() == tr[0]
        assert got[1 - side1, : len(tr[1])].tolist() == tr[1]
        assert t.wall_type.get(key, 0) == types[w.get("wall_type", "normal")]
        n_checked += 1
    assert n_checked == len(root.find("walls").findall("wall")) > 0
    assert t.wall_break.any()


def test_lone_cell_with_a_wall_per_margin_element():
    """area_proof.xml: one cell, 7 nodes, 7 margin walls (one per element): no junctions, so every
    wall end is a break and jaxleaf has the file's 7 walls."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        t = read_leafml(DATA / "area_proof.xml.gz")
    walls = _file_walls(DATA / "area_proof.xml.gz")
    assert t.n_cells == 1 and len(t.topology.wall_keys) == len(walls) == t.n_nodes == 7
    assert int(t.wall_break.sum()) == t.n_nodes
