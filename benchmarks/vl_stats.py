"""Tissue statistics of Tutorial 1B at N cells: VirtualLeaf2021's own runs against jaxleaf's.

    python benchmarks/vl_stats.py --prefix /tmp/vl-bench --cells 256 --seeds 1-4
                                  [--mechanics classic,elements] [--engines virtualleaf,jaxleaf]
                                  [--out benchmarks/results/vl_stats_256.jsonl] [--keep DIR]
    python benchmarks/vl_stats.py --table benchmarks/results/vl_stats_256.jsonl [MORE.jsonl ...]

Issue #19: "a comparison with VirtualLeaf2021's own runs where one is possible: tissue statistics
of Tutorial 1B with the default (enhanced) mechanics at 256 cells against jaxleaf with the same
flags". One JSON line per run (engine, mechanics, seed, cells, the statistics of
benchmarks/grow.py's ``tissue_stats``, wall_s, load average, machine), appended to ``--out``.

VirtualLeaf (the benchmark build of benchmarks/virtualleaf.py, ``libtutorial1Bstop.so``, which
exits once the tissue has ``VL_STOP_CELLS`` cells) runs its own data/leaves/tutorial1_init.xml
with ``rseed`` = the seed and ``compatibility_level``:

* ``classic``: 0, VirtualLeaf 2011's mechanics (jaxleaf: configs/fig2a_stiff_margin.toml as is);
* ``elements``: 0xFFFF, VirtualLeaf2021's default, enhanced mechanics (jaxleaf: the same scene
  with the effect ``wall_elements`` in place of ``wall_springs``, ``elastic_modulus`` 50 and
  ``elastic_limit`` 1.15, VirtualLeaf's defaults from src/Library/parameter.cpp);
* ``elements_corner``: jaxleaf only, ``elements`` with ``mechanics.element_rule`` =
  ``"virtualleaf_corner"`` (VirtualLeaf2021's per-corner choice of the element formula,
  src/GUI/mesh.cpp ``Mesh::DisplaceNodes``; jaxleaf's ``energy._corner_rule_dH``); VirtualLeaf's
  runs of the same mechanics are its ``elements`` runs (results/vl_stats_256_corner_rule.jsonl);
* VirtualLeaf only: ``level1`` (1, WALL_STIFFNESS_HAMILTONIAN alone) and ``sliding`` (2: wall
  sliding on the classic springs), to tell the two parts of the enhanced mechanics apart.

VirtualLeaf's mechanics flags (src/GUI/mesh.h): ``WALL_STIFFNESS_HAMILTONIAN`` is 1 and
``WALL_SLIDING`` is 3, tested as ``compatibility_level & 3`` (``activateWallReconfigurationing``),
so every level with bit 1 set also slides walls (``Mesh::ReconfigurationWallElements``, called in
``TIMESTEP`` of src/GUI/VirtualLeaf.cpp); wall elements without sliding cannot be asked for, and
levels 1 and 0xFFFF run the same mechanics. jaxleaf has no wall sliding: its ``elements`` runs are
VirtualLeaf's enhanced mechanics less the sliding. Both give the elements at a division's cut
points a stiffness (the element's, else the cell's wall stiffness, 1: src/Library/
wallelementinfo.cpp ``WallElementInfo::updateFrom``, src/GUI/cell.cpp
``Cell::splittWallElementsBetween``; jaxleaf: src/jaxleaf/mechanics/division_elements.py),
which makes them count in the wall-element energy; ``element_counts`` shows how many in each
record. (Before jaxleaf took that rule it left them unset, and no jaxleaf element of Tutorial
1B ever had a stiffness: results/vl_stats_256.jsonl's jaxleaf ``elements`` runs;
results/vl_stats_256_cut.jsonl has them with the rule; results/vl_stats_256_corners.jsonl has
both engines' ``elements`` runs again, the same statistics, with the corner counts of
:func:`element_counts`; results/vl_stats_256_corner_rule.jsonl has jaxleaf's ``elements_corner``
runs, VirtualLeaf's per-corner rule.) ``--table`` with several files keeps each file's runs
apart (the file is named in the row).

The final tissue: the benchmark build's ``MainBase::Plot`` writes nothing while ``VL_NO_OUTPUT``
is set, so here it is unset and ``xml_storage_stride`` is 1: Plot (after each relaxed step's
housekeeping) writes ``leaf.NNNNNN.xml`` (and a PNG and a PDF) every step into ``datadir``; the
stop happens in the next step's housekeeping, so the last XML is the tissue at the end of the step
that reached N cells, as jaxleaf's ``run.max_cells`` stop. It is read with
:func:`jaxleaf.read_leafml`. ``wall_s`` of a VirtualLeaf run includes that drawing and writing
(not a speed figure; benchmarks/virtualleaf.py times runs without it).

The two engines' random generators differ, so seed k of one is not seed k of the other: compare
distributions over seeds, not runs.
"""

from __future__ import annotations

import argparse
import glob
import gzip
import json
import os
import re
import shutil
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)

from grow import tissue_stats  # noqa: E402  (also puts this checkout's src on sys.path)
from virtualleaf import VirtualLeafFailed, binary, leaf_file, machine, parse_seeds, run_batch  # noqa: E402

#: mechanics name -> VirtualLeaf compatibility_level and jaxleaf's spring effect (None: only
#: VirtualLeaf has it). "level1" asks for WALL_STIFFNESS_HAMILTONIAN alone, which slides walls
#: too (``& 3``): the same mechanics as 0xFFFF. "sliding" (level 2) slides walls on classic springs.
MECHANICS = {"classic": (0, "wall_springs"), "elements": (0xFFFF, "wall_elements"),
             "elements_corner": (0xFFFF, "wall_elements"),
             "level1": (1, None), "sliding": (2, None)}
#: mechanics name -> jaxleaf's ``mechanics.element_rule`` (others: the default, per_element)
ELEMENT_RULE = {"elements_corner": "virtualleaf_corner"}
SCENE = os.path.join(HERE, "..", "configs", "fig2a_stiff_margin.toml")


def _setpar(xml, name, val):
    pat = re.compile(rf'(<par name="{name}" val=")[^"]*(")')
    if not pat.search(xml):
        raise SystemExit(f"tutorial1_init.xml: no parameter {name!r}")
    return pat.sub(rf"\g<1>{val}\g<2>", xml, count=1)


def element_counts(t):
    """Directed wall elements of ``t`` with a stiffness / a base length set (finite), and all:
    an element counts in VirtualLeaf2021's wall-element energy only with both (src/GUI/mesh.cpp
    ``extractWallData``; jaxleaf's ``_element_energy`` in src/jaxleaf/mechanics/energy.py).
    ``corners_both_active``: ring corners (of ``corners``) whose two elements both have both;
    VirtualLeaf uses the wall-element formula for a moved corner only there (``Mesh::
    DisplaceNodes``: ``bl_minus_1>0 && bl_plus_1>0``, else the classic springs for both), jaxleaf
    for every such element; ``active_in_active_corner``: the elements that have both and lie
    in at least one such corner."""
    import numpy as np

    stiff, base = t.element_arrays()
    act = np.isfinite(stiff) & np.isfinite(base) & (base > 0)
    both = act & act[t.topology.he_nexti]  # the corner at he_next, between h and its successor
    in_corner = both | both[t.topology.he_previ]
    return {"elements": int(stiff.size),
            "elements_with_stiffness": int(np.isfinite(stiff).sum()),
            "elements_with_base_length": int(np.isfinite(base).sum()),
            "corners": int(stiff.size), "corners_both_active": int(both.sum()),
            "active_in_active_corner": int((act & in_corner).sum())}


def read_cells(path):
    """``(tissue, note)``: the LeafML file read by :func:`jaxleaf.read_leafml`. Where its
    ``<walls>`` list does not match the cells' rings (VirtualLeaf's wall sliding moves nodes
    between cells, src/GUI/mesh.cpp ``Mesh::ReconfigurationWallElement``, and leaves walls such
    as one from node 20 to node 20, between cells that no longer touch, or two for one wall),
    the file is read again without ``<walls>`` and the cells' ``<wall w>`` references, and
    ``note`` is the
    reader's message. The statistics need only nodes and rings (jaxleaf derives the walls from
    the rings); walls carry only transporters and types, none in Tutorial 1B."""
    import jaxleaf
    from jaxleaf.io.leafml import LeafMLError

    try:
        return jaxleaf.read_leafml(path), None
    except LeafMLError as e:
        if "has no counterpart" not in str(e) and "both describe" not in str(e):
            raise
        note = str(e).split(": ", 1)[-1]
    with open(path) as f:
        xml = f.read()
    xml, n = re.subn(r"<walls\b.*?</walls>", "", xml, count=1, flags=re.S)
    if n != 1:
        raise SystemExit(f"{path}: {note}, and no <walls> element to leave out")
    xml = re.sub(r"<wall w=\"\d+\"\s*/>", "", xml)  # the cells' references to them
    bare = path + ".nowalls.xml"
    with open(bare, "w") as f:
        f.write(xml)
    return jaxleaf.read_leafml(bare), note


def run_virtualleaf(prefix, cells, seed, mechanics, keep=None):
    """One VirtualLeaf run to ``cells`` cells; returns ``(record, tissue)`` (the last XML, also
    written gzipped into ``keep`` where given)."""
    _, plugin = binary(prefix)
    level = MECHANICS[mechanics][0]
    work = tempfile.mkdtemp(prefix="vl-stats-")
    try:
        leaf = leaf_file(prefix, os.path.join(work, "leaf.xml"), seed, 2.0)
        with open(leaf) as f:
            xml = f.read()
        xml = _setpar(xml, "compatibility_level", level)
        xml = _setpar(xml, "xml_storage_stride", 1)
        with open(leaf, "w") as f:
            f.write(xml)
        try:
            wall = run_batch(prefix, os.path.basename(plugin), leaf,
                             env={"VL_STOP_CELLS": str(cells)}, output=True)
        except VirtualLeafFailed as e:
            raise SystemExit(f"VirtualLeaf seed {seed} {mechanics}: exited {e.status} "
                             f"after {e.wall:.1f} s: {e.message}") from None
        xmls = sorted(glob.glob(os.path.join(work, "leaf.[0-9]*.xml")))
        if not xmls:
            raise SystemExit(f"VirtualLeaf seed {seed} {mechanics}: wrote no leaf.NNNNNN.xml")
        if keep:
            os.makedirs(keep, exist_ok=True)
            with open(xmls[-1], "rb") as f, gzip.open(os.path.join(
                    keep, f"vl_{mechanics}_seed{seed}_{cells}.xml.gz"), "wb") as g:
                shutil.copyfileobj(f, g)
        t, walls_note = read_cells(xmls[-1])
        rec = {"engine": "VirtualLeaf2021", "mechanics": mechanics,
               "compatibility_level": level, "seed": seed, "cells": t.n_cells,
               # the file's number: Mesh::getTime(), VirtualLeaf's time step counter
               "vl_time": int(os.path.basename(xmls[-1]).split(".")[1]),
               "wall_s": round(wall, 2), **tissue_stats(t), **element_counts(t)}
        if walls_note:
            rec["walls_ignored"] = walls_note
        return rec, t
    finally:
        shutil.rmtree(work, ignore_errors=True)


def run_jaxleaf(cells, seed, mechanics):
    """configs/fig2a_stiff_margin.toml (Tutorial 1B) to ``cells`` cells with ``seed``."""
    from jaxleaf.scene.runner import run
    from jaxleaf.scene.scene import load_scene

    spring = MECHANICS[mechanics][1]
    scene = load_scene(SCENE, **{"effects.enabled": ["area", spring, "growth", "division",
                                                     "yielding"],
                                 "mechanics.element_rule": ELEMENT_RULE.get(mechanics,
                                                                            "per_element"),
                                 "run.seed": seed, "run.max_cells": cells, "run.steps": 20000})
    t0 = time.perf_counter()
    res = run(scene, out=None, progress=False)
    wall = time.perf_counter() - t0
    t = res.tissue
    rec = {"engine": "jaxleaf", "mechanics": mechanics, "effect": spring,
           "element_rule": ELEMENT_RULE.get(mechanics, "per_element"), "seed": seed,
           "cells": t.n_cells, "steps": len(next(iter(res.history.values()), [])),
           "wall_s": round(wall, 2), **tissue_stats(t), **element_counts(t)}
    return rec, t


def summarize(recs, key=lambda r: (r["engine"], r["mechanics"])):
    """``key(record) -> {stat: (mean, sd, n)}`` over seeds (key: engine and mechanics)."""
    import numpy as np

    groups = {}
    for r in recs:
        if "error" in r:
            continue
        groups.setdefault(key(r), []).append(r)
    out = {}
    for key, rs in sorted(groups.items()):
        out[key] = {}
        for s in ("cells", "mean_neighbours_interior", "fraction_hexagons", "convexity"):
            v = np.array([r[s] for r in rs], float)
            out[key][s] = (float(v.mean()), float(v.std(ddof=1)) if v.size > 1 else 0.0, v.size)
    return out


def table(paths):
    """Markdown table of results files: mean +- sample standard deviation over seeds; with
    several files, each file's runs are a group of their own (its name in the row)."""
    paths = [paths] if isinstance(paths, str) else list(paths)
    recs = []
    for path in paths:
        with open(path) as f:
            recs += [dict(json.loads(line), _file=os.path.basename(path))
                     for line in f if line.strip()]
    many = len(paths) > 1
    rows = [("| file " if many else "") + "| engine | mechanics | runs | cells | "
            "mean neighbours (interior) | hexagons | convexity |",
            ("|---" if many else "") + "|---|---|---|---|---|---|---|"]
    key = (lambda r: (r["_file"], r["engine"], r["mechanics"])) if many else None
    for k, st in summarize(recs, *([key] if key else [])).items():
        n = st["cells"][2]
        e, m = k[-2:]
        rows.append((f"| {k[0]} " if many else "") + f"| {e} | {m} | {n} | "
                    f"{st['cells'][0]:.0f} | " + " | ".join(
            f"{st[k][0]:.3f} +- {st[k][1]:.3f}" for k in
            ("mean_neighbours_interior", "fraction_hexagons", "convexity")) + " |")
    failed = [r for r in recs if "error" in r]
    if failed:
        rows.append(f"\n{len(failed)} failed: " + "; ".join(
            f"{r['engine']} {r['mechanics']} seed {r['seed']}: {r['error']}" for r in failed))
    return "\n".join(rows)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--prefix", help="benchmarks/virtualleaf.py's build")
    p.add_argument("--table", default=None, metavar="JSONL", nargs="+",
                   help="only print a Markdown table of results files")
    p.add_argument("--cells", type=int, default=256)
    p.add_argument("--seeds", default="1-4", help="e.g. 1-4 or 1,3,5")
    p.add_argument("--mechanics", default="classic,elements")
    p.add_argument("--engines", default="virtualleaf,jaxleaf")
    p.add_argument("--out", default=None, help="append JSON lines here")
    p.add_argument("--keep", default=None, help="keep VirtualLeaf's final XMLs (gzipped) here")
    a = p.parse_args(argv)
    if a.table:
        print(table(a.table))
        return 0
    if not a.prefix:
        p.error("--prefix is required (the VirtualLeaf build)")
    mechs = a.mechanics.split(",")
    engines = a.engines.split(",")
    for m in mechs:
        if m not in MECHANICS:
            p.error(f"--mechanics: {m!r} is not one of {', '.join(MECHANICS)}")
    for e in engines:
        if e not in ("virtualleaf", "jaxleaf"):
            p.error(f"--engines: {e!r} is not virtualleaf or jaxleaf")
    import jaxleaf

    jaxleaf.enable_x64()
    recs = []
    for m in mechs:  # sequential: the machine is shared
        for seed in parse_seeds(a.seeds):
            for e in engines:
                if e == "virtualleaf" and m in ELEMENT_RULE:
                    continue  # VirtualLeaf's own rule: its "elements" runs
                if e == "virtualleaf":
                    try:
                        rec, _ = run_virtualleaf(a.prefix, a.cells, seed, m, a.keep)
                    except SystemExit as err:  # a crashed run is recorded, not dropped
                        print(err, file=sys.stderr, flush=True)
                        rec = {"engine": "VirtualLeaf2021", "mechanics": m, "seed": seed,
                               "error": str(err)}
                elif MECHANICS[m][1] is None:
                    continue  # jaxleaf has no wall sliding
                else:
                    rec, _ = run_jaxleaf(a.cells, seed, m)
                rec.update(machine())
                recs.append(rec)
                line = json.dumps(rec)
                print(line, flush=True)
                if a.out:
                    with open(a.out, "a") as f:
                        f.write(line + "\n")
    for (e, m), st in summarize(recs).items():
        print(f"{e:16s} {m:9s} " + "  ".join(f"{k} {mu:.3f} +- {sd:.3f} (n={n})"
                                            for k, (mu, sd, n) in st.items()), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
