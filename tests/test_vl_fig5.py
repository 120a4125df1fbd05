"""benchmarks/vl_fig5.py without VirtualLeaf: the tests' statistics on tissues whose answer is
known, and the leaf file it gives VirtualLeaf (a valid LeafML with the variant's changes)."""

import gzip
import importlib.util
import re

import numpy as np
import pytest
from helpers import REPO

import jaxleaf
from jaxleaf import hex_tissue

LEAF = REPO / "configs" / "leaves" / "auxin_growth.xml.gz"


def _module():
    spec = importlib.util.spec_from_file_location("vl_fig5", REPO / "benchmarks" / "vl_fig5.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


vl_fig5 = _module()


def _patch(auxin_at):
    """A 5 x 5 hexagon patch with auxin 1 in the cells ``auxin_at(rn, margin)`` picks, 0 else."""
    t = hex_tissue(5, 5, radius=10.0)
    cen = np.array([t.pos[r].mean(axis=0) for r in t.cells])
    a = t.areas()
    r = np.hypot(*(cen - (cen * a[:, None]).sum(0) / a.sum()).T)
    margin = np.array([any(k[1] == -1 and k[0] == i for k in t.topology.wall_keys)
                       for i in range(t.n_cells)])
    rn = r / r[margin].mean()
    t.chem = np.zeros((t.n_cells, 2))
    t.chem[auxin_at(rn, margin), 0] = 1.0
    return t, rn, margin


def test_frame_stats_central_and_perimeter_auxin():
    t, rn, margin = _patch(lambda rn, m: rn < 0.5)
    s = vl_fig5.frame_stats(t)
    inner = rn < 0.5
    assert s["n"] == 25 and inner.sum() >= 1 and s["max_depth"] == 2
    assert s["enrich"] == pytest.approx(1 / inner.mean())  # all the auxin in the inner cells
    assert s["rn_max"] < 0.5 and not s["margin_max"] and s["depth_max"] >= 1
    t, rn, margin = _patch(lambda rn, m: m)
    s = vl_fig5.frame_stats(t)
    assert s["enrich"] == 0.0 and s["margin_max"] and s["rn_max"] > 0.5
    assert s["n_big"] == 0  # equal margin neighbours: no cell above all of its neighbours
    t.chem[np.nonzero(margin)[0][0], 0] = 2.0
    s = vl_fig5.frame_stats(t)
    assert s["n_big"] == 1 and s["big_outer"] and s["c_max"] == 2.0


def test_summarize_phases():
    frames = [dict(n=n, enrich=e, rn_max=r, margin_max=m, max_depth=1, n_big=1, big_outer=True,
                   convexity=0.9) for n, e, r, m in
              [(10, 2.0, 0.2, False), (15, 1.0, 0.9, True), (95, 0.5, 0.8, True),
               (120, 0.1, 0.3, False)]]
    s = vl_fig5.summarize(frames)
    assert s["early_frames"] == 2 and s["early_enrich"] == 1.5 and s["early_interior_max"] == 0.5
    assert s["late90_frames"] == 2 and s["late90_enrich"] == 0.3 and s["late90_outer"] == 0.5
    assert s["late100_frames"] == 1 and s["late100_outer"] == 0.0 and s["end_n"] == 120


@pytest.mark.parametrize("variant", ["shipped", "fig5"])
def test_leaf_xml_variants(tmp_path, variant):
    xml = gzip.open(LEAF, "rt").read()
    out = vl_fig5.leaf_xml(xml, variant, seed=3, level=0, stride=5, datadir=str(tmp_path))
    for name, val in (("rseed", "3"), ("compatibility_level", "0"), ("xml_storage_stride", "50"),
                      ("datadir", str(tmp_path)),
                      ("leaf_tip_source", "0.0005" if variant == "fig5" else "0.0001")):
        assert re.search(rf'<par name="{name}" val="{re.escape(val)}"/>', out), name
    f = tmp_path / "leaf.xml"
    f.write_text(out)
    t, t0 = jaxleaf.read_leafml(f), jaxleaf.read_leafml(LEAF)
    assert t.n_cells == t0.n_cells == 4
    np.testing.assert_array_equal(t.pos, t0.pos)
    membrane = np.array([v for v in t.wall_state.values()])
    if variant == "fig5":  # jaxleaf's initial_conditions: no auxin, PIN stock 1, no membrane PIN
        np.testing.assert_array_equal(t.chem, [[0.0, 1.0]] * 4)
        assert np.all(membrane == 0)
    else:  # the file's own state
        np.testing.assert_array_equal(t.chem, t0.chem)
        assert membrane.max() > 0.2
