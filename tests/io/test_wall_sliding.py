"""VirtualLeaf2021's wall sliding (issue #19): jaxleaf does not have it (docs/wall_sliding.md
says why). What is tested: which ``compatibility_level`` asks for it (``WALL_SLIDING`` is the mask
3 in src/GUI/mesh.h, tested as ``compatibility_level & 3``), that :func:`mechanics_terms` says so
in one line instead of dropping it silently, and that the walls VirtualLeaf's sliding leaves behind
(a wall from a node to itself, src/Library/cellwallcurve.cpp ``CellWallCurve::removeSpike``) are
read as what they are: no wall element."""

import warnings
import xml.etree.ElementTree as ET

import pytest
from helpers import DATA

from jaxleaf.io.leafml import (
    LeafMLError,
    asks_for_wall_sliding,
    mechanics_terms,
    read_leafml,
    write_leafml,
)
from jaxleaf.io.snapshot import tissue_diff
from jaxleaf.tissue.construct import grid


@pytest.mark.parametrize("level, slides", [
    (0, False), (1, True), (2, True), (3, True), (4, False), (5, True), (6, True), (8, False),
    (12, False), (0xFFFF, True), (None, True)])  # None: no parameter, VirtualLeaf's 0xFFFF
def test_sliding_is_the_mask_3_of_mesh_h(level, slides):
    params = {} if level is None else {"compatibility_level": level}
    assert asks_for_wall_sliding(params) is slides


def test_mechanics_terms_says_in_one_line_that_sliding_is_missing():
    for level, terms in ((65535, ("area", "wall_elements")), (1, ("area", "wall_elements")),
                         (2, ("area", "wall_springs"))):
        with pytest.warns(UserWarning, match=rf"^leaf\.xml: compatibility_level {level} asks "
                          r"for VirtualLeaf2021's wall sliding") as rec:
            assert mechanics_terms({"compatibility_level": level}, source="leaf.xml") == terms
        assert len(rec) == 1 and "\n" not in str(rec[0].message)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # levels without sliding, or warn=False: no complaint
        assert mechanics_terms({"compatibility_level": 0}) == ("area", "wall_springs")
        assert mechanics_terms({"compatibility_level": 4}) == ("area", "wall_springs")
        assert mechanics_terms({}, warn=False) == ("area", "wall_elements")


def _with_extra_wall(tmp_path, t, c1, c2, node, transporters=()):
    """``t`` written as LeafML plus one wall between cells ``c1`` and ``c2`` from ``node`` to
    itself, length 0, referred to by both cells: what VirtualLeaf writes after its sliding
    shortened a one-element wall (``WallBase::replaceNode``; ``SetLength`` gives 0)."""
    f = write_leafml(tmp_path / "plain.xml", t)
    root = ET.parse(f).getroot()
    walls = root.find("walls")
    index = len(walls.findall("wall"))
    w = ET.SubElement(walls, "wall", index=str(index), c1=str(c1), c2=str(c2), n1=str(node),
                      n2=str(node), length="0", viz_flux="0", wall_type="normal")
    for side in ("transporters1", "transporters2"):
        tr = ET.SubElement(w, side)
        for v in transporters:
            ET.SubElement(tr, "val", v=repr(float(v)))
    cells = root.find("cells").findall("cell")
    for c in (c1, c2):
        ET.SubElement(cells[c], "wall", w=str(index))
    out = tmp_path / "slid.xml"
    ET.ElementTree(root).write(out)
    return f, out, index


def test_wall_from_a_node_to_itself_between_cells_that_no_longer_touch(tmp_path):
    """2x2 grid: cells 0 and 3 meet only at the centre node 4, with no element in common, as
    cells C and c3 of a slide whose C/c3 wall was the one element from c to b."""
    t = grid(2, 2)
    assert 4 in t.cells[0] and 4 in t.cells[3]
    plain, slid, index = _with_extra_wall(tmp_path, t, 0, 3, 4)
    with pytest.warns(UserWarning, match=rf"slid\.xml: 1 wall\(s\) run from a node to itself "
                      rf".* left out: wall {index}$"):
        u = read_leafml(slid)
    u.validate()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        ref = read_leafml(plain)
    assert tissue_diff(ref, u) == []
    assert u.topology.wall_keys == ref.topology.wall_keys


def test_wall_from_a_node_to_itself_inside_a_wall_of_the_same_pair(tmp_path):
    """Cells 0 and 1 of a 3x1 grid with split sides share the wall 2-8-13; a leftover wall of
    the same pair at its middle node 8 must not cut it there (before, the reader made node 8 a
    wall break, and the file's wall 2-13 then had no counterpart)."""
    t = grid(3, 1, sub=2)
    shared = set(t.cells[0]) & set(t.cells[1])
    assert shared == {2, 8, 13}
    plain, slid, _ = _with_extra_wall(tmp_path, t, 0, 1, 8)
    with pytest.warns(UserWarning, match="run from a node to itself"):
        u = read_leafml(slid)
    assert not u.wall_break.any()
    assert tissue_diff(read_leafml(plain), u) == []


def test_wall_from_a_node_to_itself_with_transporters_is_refused(tmp_path):
    """Its transporters would be lost (VirtualLeaf keeps them on the zero-length wall)."""
    _, slid, index = _with_extra_wall(tmp_path, grid(2, 2), 0, 3, 4, transporters=(0.0, 0.25))
    with pytest.raises(LeafMLError) as e:
        read_leafml(slid)
    msg = str(e.value)
    assert "\n" not in msg and msg.startswith(str(slid))
    assert f"wall {index} runs from node 4 to itself" in msg and "would be lost" in msg


def test_virtualleaf_output_after_sliding_reads():
    """VirtualLeaf2021's own output after wall sliding (tests/data/virtualleaf2021_output: Tutorial
    1B, compatibility_level 2, 64 cells). Its two walls from a node to itself (one between cells
    that no longer touch, one of a pair that touches elsewhere) are the only walls without a
    counterpart: they are left out, every other wall of the file is one jaxleaf wall with the
    file's end nodes."""
    import gzip

    f = DATA / "virtualleaf2021_output" / "vl_sliding_seed2_64.xml.gz"
    root = ET.fromstring(gzip.decompress(f.read_bytes()))
    walls = [tuple(int(w.get(a)) for a in ("index", "c1", "c2", "n1", "n2"))
             for w in root.find("walls").findall("wall")]
    empty = [w for w in walls if w[3] == w[4]]
    assert sorted(w[0] for w in empty) == [4, 9]
    with pytest.warns(UserWarning, match=r"2 wall\(s\) run from a node to itself .* wall 9 and "
                      "1 more"):
        t = read_leafml(f)
    t.validate()
    assert t.n_cells == 64
    topo = t.topology
    ours = {(k[0], k[1], frozenset(topo.wall_nodes[w].tolist()))
            for w, k in enumerate(topo.wall_keys)}
    theirs = {(min(c1, c2) if min(c1, c2) >= 0 else max(c1, c2),
               max(c1, c2) if min(c1, c2) >= 0 else -1, frozenset((n1, n2)))
              for _, c1, c2, n1, n2 in walls if n1 != n2}
    assert ours == theirs and len(theirs) == len(walls) - 2
