"""VirtualLeaf2021's LateralRoot and CellTypes plugins, run by VirtualLeaf itself and by jaxleaf.

    python benchmarks/vl_models.py --prefix /tmp/vl-bench --model lateral_root --seeds 1-3
        [--mechanics elements,classic] [--engines virtualleaf,jaxleaf] [--steps 200]
        [--out benchmarks/results/vl_lateral_root.jsonl]
    python benchmarks/vl_models.py --prefix /tmp/vl-bench --model cell_types --seeds 1-3 --steps 10
    python benchmarks/vl_models.py --table benchmarks/results/vl_lateral_root.jsonl

Issue #19: the LateralRoot and CellTypes scenes "with a test of what the model is for (... the
lateral root's founder cells divide as the model prescribes; cell types switch as CellTypes
says)", compared with VirtualLeaf's own runs. One JSON line per run (engine, mechanics, seed, a
series of frame statistics, the division events, machine, load average, commits).

Both engines run VirtualLeaf's data/leaves/lateralRoot.xml (configs/leaves/lateralRoot.xml.gz)
with the file's parameters and ``rseed`` = the seed, ``--steps`` relaxed steps:

* VirtualLeaf: ``VirtualLeaf -b -m liblateralRoot.so`` (or ``libCellTypes.so``) through
  :func:`virtualleaf.run_batch`, with ``maxt = steps * rd_dt`` (its batch loop in src/GUI/
  VirtualLeaf.cpp ``main`` runs ``TimeStep`` while the time is below ``maxt``, and the time
  advances by ``rd_dt`` only in a relaxed step's ``Mesh::ReactDiffuse``), ``xml_storage_stride``
  = ``rd_dt`` (``MainBase::Plot`` writes ``leaf.NNNNNN.xml``, NNNNNN the time, after every
  relaxed step's housekeeping and reaction step, and once after reading the file) and
  ``compatibility_level`` 65535 (the file's: wall elements and wall sliding) for ``elements``, 0
  (VirtualLeaf 2011's springs) for ``classic``, 2 (wall sliding on the classic springs; no
  jaxleaf counterpart) for ``sliding``.
* jaxleaf: configs/lateral_root.toml or configs/cell_types.toml with ``run.seed``, ``run.steps``
  and a snapshot every step; ``elements`` is the effect ``wall_elements`` with
  ``mechanics.element_rule`` (``--element-rule``, default the scene's), ``elastic_modulus`` 50 (the
  file's) and ``elastic_limit`` 1.15 (VirtualLeaf's default, src/Library/parameter.h
  DEFAULT_ELASTIC_LIMIT: the file has none), ``classic`` the effect ``wall_springs``; jaxleaf has
  no wall sliding.

The statistics are computed the same way for both engines from node positions, cell rings, cell
types and ``c0`` (:func:`lateral_root_stats`, :func:`cell_types_stats`). VirtualLeaf's files are
read with :func:`vl_arrays` (ElementTree: ``<nodes>``, each ``<cell>``'s ``index``,
``cell_type``, ring and ``<chem>``), not with :func:`jaxleaf.read_leafml`, which refuses some of
them: in the enhanced mechanics a cell can collapse to a negative area (cell 136 of seed 1 at
time 640, area -0.56: a ring "oriented against the other cells"), and VirtualLeaf goes on. Such
cells are counted (``negative_area_cells``). A division event (:func:`division_events`) is a
type-3 cell index present in a frame and absent from the one before; its sibling is the type-3
cell that was active before; in both engines the frame after a division is taken right after the
housekeeping that divided (before any relaxation), so the centroids are OnDivide's.

The engines' random generators differ, so seed k of one is not seed k of the other: compare
distributions over seeds, not runs.
"""

from __future__ import annotations

import argparse
import glob
import gzip
import json
import os
import subprocess
import sys
import tempfile
import xml.etree.ElementTree as ET

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
REPO = os.path.dirname(HERE)
sys.path.insert(0, HERE)
sys.path.insert(0, os.path.join(REPO, "src"))

from virtualleaf import VirtualLeafFailed, machine, parse_seeds, run_batch, set_pars  # noqa: E402

LEAF = os.path.join(REPO, "configs", "leaves", "lateralRoot.xml.gz")
#: model -> (VirtualLeaf plugin library, jaxleaf scene)
MODELS = {"lateral_root": ("liblateralRoot.so", "lateral_root.toml"),
          "cell_types": ("libCellTypes.so", "cell_types.toml")}
#: mechanics -> (VirtualLeaf compatibility_level, jaxleaf spring effect)
#: (None: VirtualLeaf only; "sliding", level 2 = WALL_SLIDING without the element energy, tells
#: the two parts of the enhanced mechanics apart, as in vl_stats.py)
MECHANICS = {"elements": (0xFFFF, "wall_elements"), "classic": (0, "wall_springs"),
             "sliding": (2, None)}
FOUNDER = 3  # lateralRoot.cpp: CellType()==3
RD_DT = 10.0  # the file's rd_dt: VirtualLeaf's time per relaxed step


# ------------------------------------------------------------------ frames as arrays
def vl_arrays(path) -> dict:
    """A VirtualLeaf LeafML file as arrays: ``pos`` ``(N, 2)``, ``rings`` (list of ``(k,)`` node
    indices), ``index`` ``(C,)`` (the cells' ``index``, stable over a run: a new cell gets the next
    one), ``cell_type`` ``(C,)``, ``c0`` ``(C,)`` (0 where a cell has no ``<chem>`` value, as
    VirtualLeaf's default), ``time`` (the leaf's ``simtime``), ``stiff_elements`` (the cells'
    ``<node stiffness>`` that are not NaN: wall elements with a stiffness, which count in the
    wall-element energy)."""
    root = ET.parse(path).getroot()
    nodes = root.find("nodes").findall("node")
    pos = np.zeros((len(nodes), 2))
    for k, nd in enumerate(nodes):  # VirtualLeaf's own files number them by order (no ``nr``)
        pos[int(nd.get("nr", k))] = float(nd.get("x")), float(nd.get("y"))
    rings, index, ctype, c0, stiff = [], [], [], [], 0
    for c in root.find("cells").findall("cell"):
        rings.append(np.array([int(n.get("n")) for n in c.findall("node")]))
        stiff += sum(np.isfinite(float(n.get("stiffness", "nan"))) for n in c.findall("node"))
        index.append(int(c.get("index")))
        ctype.append(int(c.get("cell_type")))
        ch = c.find("chem")
        vals = [] if ch is None else [float(v.get("v")) for v in ch.findall("val")]
        c0.append(vals[0] if vals else 0.0)
    return {"pos": pos, "rings": rings, "index": np.array(index), "cell_type": np.array(ctype),
            "c0": np.array(c0), "time": float(root.get("simtime", "nan")),
            "stiff_elements": int(stiff)}


def jaxleaf_arrays(t) -> dict:
    """The same arrays from a jaxleaf :class:`Tissue` (cell ``i``'s index is ``i``: a division
    appends the new cell)."""
    c0 = np.asarray(t.chem[:, 0]) if t.chem.shape[1] else np.zeros(t.n_cells)
    return {"pos": np.asarray(t.pos), "rings": [np.asarray(r) for r in t.cells],
            "index": np.arange(t.n_cells), "cell_type": np.asarray(t.cell["cell_type"]),
            "c0": c0, "time": float(t.time),
            "stiff_elements": int(np.isfinite(t.element_arrays()[0]).sum())}


def _moments(p):
    """Signed area and first and second area moments ``(A, Sx, Sy, Sxx, Syy, Sxy)`` of a polygon
    ``p`` ``(k, 2)`` (Green's theorem; the signs follow the ring's orientation)."""
    q = np.roll(p, -1, axis=0)
    x0, y0, x1, y1 = p[:, 0], p[:, 1], q[:, 0], q[:, 1]
    c = x0 * y1 - x1 * y0
    return np.array([c.sum() / 2, ((x0 + x1) * c).sum() / 6, ((y0 + y1) * c).sum() / 6,
                     ((x0 * x0 + x0 * x1 + x1 * x1) * c).sum() / 12,
                     ((y0 * y0 + y0 * y1 + y1 * y1) * c).sum() / 12,
                     ((x0 * y1 + 2 * x0 * y0 + 2 * x1 * y1 + x1 * y0) * c).sum() / 24])


def _cells(a):
    """``(C, 6)`` moments of every cell, oriented so that the tissue's total area is positive."""
    m = np.array([_moments(a["pos"][r]) for r in a["rings"]])
    return m if m[:, 0].sum() > 0 else -m


def _region(m):
    """Area, centroid ``(2,)``, aspect ratio (long / short axis of the inertia ellipse) and the
    long axis' angle (degrees, 0..180) of the union of cells with moments ``m`` ``(k, 6)``."""
    A, sx, sy, sxx, syy, sxy = m.sum(axis=0)
    cx, cy = sx / A, sy / A
    cov = np.array([[sxx / A - cx * cx, sxy / A - cx * cy], [sxy / A - cx * cy, syy / A - cy * cy]])
    w, v = np.linalg.eigh(cov)
    ang = float(np.degrees(np.arctan2(v[1, 1], v[0, 1])) % 180.0)
    return float(A), np.array([cx, cy]), float(np.sqrt(w[1] / max(w[0], 1e-300))), ang


def _active(c0, ctype):
    """lateralRoot.cpp ``CellHouseKeeping``: type 3 and (c0 > 0.5 or c0 < 0.001)."""
    return (ctype == FOUNDER) & ((c0 > 0.5) | (c0 < 0.001))


def lateral_root_stats(a) -> dict:
    """One frame's LateralRoot statistics: cells; founder-lineage cells (type 3), active
    (dividing) and stopped ones; the lineage's area (area units), its centroid's distance from
    the tissue's centroid over the tissue's radius ``sqrt(A / pi)``, its aspect ratio and long
    axis angle (inertia ellipse of the union of its cells); cells of negative area."""
    m = _cells(a)
    ct, c0 = a["cell_type"], a["c0"]
    f = ct == FOUNDER
    act = _active(c0, ct)
    A, cen, _, _ = _region(m)
    rec = {"time": a["time"], "cells": int(len(ct)), "founder_cells": int(f.sum()),
           "active": int(act.sum()), "stopped": int((f & ~act).sum()),
           "stopped_c0_049": int((f & np.isclose(c0, 0.49)).sum()),
           "negative_area_cells": int((m[:, 0] < 0).sum()), "tissue_area": A,
           "stiff_elements": a["stiff_elements"]}
    fa, fc, asp, ang = _region(m[f])
    rec.update(founder_area=fa, founder_offset=float(np.linalg.norm(fc - cen) / np.sqrt(A / np.pi)),
               founder_aspect=asp, founder_angle_deg=ang)
    return rec


def cell_types_stats(a) -> dict:
    """One frame's CellTypes statistics: cells of each type, and where each type is: the
    centroid of its cells' union, its distance from the tissue's centroid over the tissue's
    radius ``sqrt(A / pi)``; also the type of every cell by index (to see switches)."""
    m = _cells(a)
    A, cen, _, _ = _region(m)
    rec = {"time": a["time"], "cells": int(len(a["cell_type"])), "tissue_area": A,
           "negative_area_cells": int((m[:, 0] < 0).sum()), "stiff_elements": a["stiff_elements"]}
    for ty in np.unique(a["cell_type"]):
        sel = a["cell_type"] == ty
        _, c, _, _ = _region(m[sel])
        rec[f"type{ty}_cells"] = int(sel.sum())
        rec[f"type{ty}_offset"] = float(np.linalg.norm(c - cen) / np.sqrt(A / np.pi))
    order = np.argsort(a["index"])
    rec["types_by_index"] = a["cell_type"][order].tolist()
    return rec


def division_events(frames) -> list[dict]:
    """Founder divisions between consecutive frames (arrays of :func:`vl_arrays` /
    :func:`jaxleaf_arrays`): per new cell, the step, its type and for a type-3 cell its
    sibling (the type-3 cell active in the frame before: the only one that can divide) and
    whether the daughter with the smaller area centroid x got c0 = 0.49 and the other 1
    (OnDivide's rule). ``active_before`` is given
    where the frame before had not exactly one active type-3 cell (then no sibling is named)."""
    out = []
    for k in range(1, len(frames)):
        prev, cur = frames[k - 1], frames[k]
        old = set(prev["index"].tolist())
        cidx = {i: j for j, i in enumerate(cur["index"])}
        new = [j for j, i in enumerate(cur["index"]) if i not in old]
        if not new:
            continue
        m = _cells(cur)
        cx = m[:, 1] / m[:, 0]
        was_active = prev["index"][_active(prev["c0"], prev["cell_type"])].tolist()
        for d in new:
            ev = {"step": k, "type": int(cur["cell_type"][d])}
            if cur["cell_type"][d] == FOUNDER:
                sib = [cidx[i] for i in was_active if i in cidx]
                if len(sib) == 1:
                    p = sib[0]
                    left, right = (d, p) if cx[d] < cx[p] else (p, d)
                    ev.update(sibling=int(cur["index"][p]), left_c0=float(cur["c0"][left]),
                              right_c0=float(cur["c0"][right]),
                              left_stops=bool(np.isclose(cur["c0"][left], 0.49)
                                              and np.isclose(cur["c0"][right], 1.0)))
                else:
                    ev["active_before"] = len(sib)
            out.append(ev)
    return out


STATS = {"lateral_root": lateral_root_stats, "cell_types": cell_types_stats}


# ------------------------------------------------------------------ the engines
def run_virtualleaf(prefix, model, seed, mechanics, steps, keep=None):
    """One VirtualLeaf run; returns the list of frame arrays (time 0, then every step)."""
    plugin = MODELS[model][0]
    work = tempfile.mkdtemp(prefix=f"vl-{model}-")
    try:
        with gzip.open(LEAF, "rt") as f:
            xml = f.read()
        xml = set_pars(xml, {"rseed": seed, "maxt": steps * RD_DT, "xml_storage_stride": int(RD_DT),
                             "compatibility_level": MECHANICS[mechanics][0], "datadir": work},
                       where=LEAF)
        leaf = os.path.join(work, "leaf.xml")
        with open(leaf, "w") as f:
            f.write(xml)
        wall = run_batch(prefix, plugin, leaf, output=True)
        paths = sorted(glob.glob(os.path.join(work, "leaf.[0-9]*.xml")))
        if keep:
            os.makedirs(keep, exist_ok=True)
            with open(paths[-1], "rb") as f, gzip.open(os.path.join(
                    keep, f"vl_{model}_{mechanics}_seed{seed}.xml.gz"), "wb") as g:
                g.write(f.read())
        return [vl_arrays(p) for p in paths], wall
    finally:
        import shutil

        shutil.rmtree(work, ignore_errors=True)


def run_jaxleaf(model, seed, mechanics, steps, element_rule=None):
    """One jaxleaf run of the model's scene; returns the frame arrays (step 0, then every step),
    the wall time and the element rule used."""
    import time
    import warnings

    from jaxleaf import load_scene, read_snapshot, run
    from jaxleaf.scene.runner import list_frames

    sets = [f"run.seed={seed}", f"run.steps={steps}", "run.save_every=1", "run.max_cells=0",
            "output.pictures=false", "output.movie=false"]
    effect = MECHANICS[mechanics][1]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the file's VirtualLeaf parameters jaxleaf does not use
        s = load_scene(os.path.join(REPO, "configs", MODELS[model][1]), sets=sets)
        enabled = [e if e not in ("wall_springs", "wall_elements") else effect
                   for e in s["effects"]["enabled"]]
        sets.append("effects.enabled=" + json.dumps(enabled))
        if effect == "wall_elements":
            sets += ["mechanics.elastic_modulus=50.0", "mechanics.elastic_limit=1.15"]
            if element_rule:
                sets.append(f'mechanics.element_rule="{element_rule}"')
        else:  # the scenes' virtualleaf_corner rule needs wall_elements
            sets.append('mechanics.element_rule="per_element"')
        s = load_scene(os.path.join(REPO, "configs", MODELS[model][1]), sets=sets)
    rule = s["mechanics"].get("element_rule") if effect == "wall_elements" else None
    out = tempfile.mkdtemp(prefix=f"jx-{model}-")
    try:
        t0 = time.perf_counter()
        run(s, out=os.path.join(out, "run"), progress=False, render=False)
        wall = time.perf_counter() - t0
        frames = [jaxleaf_arrays(read_snapshot(p)) for p in
                  list_frames(__import__("pathlib").Path(out) / "run")]
        return frames, wall, rule
    finally:
        import shutil

        shutil.rmtree(out, ignore_errors=True)


def record(model, frames, every=10):
    """Summary of one run: the statistics every ``every`` steps and at the end, the division
    events, and for CellTypes the cells whose type changed (by index) over the run."""
    stats = STATS[model]
    idx = sorted(set(range(0, len(frames), every)) | {len(frames) - 1})
    series = []
    for k in idx:
        r = stats(frames[k])
        r.pop("types_by_index", None)
        series.append(dict(step=k, **r))
    rec = {"steps": len(frames) - 1, "final": series[-1], "series": series}
    if model == "lateral_root":
        ev = division_events(frames)
        fe = [e for e in ev if e["type"] == FOUNDER]
        rec.update(divisions=len(ev), founder_divisions=len(fe),
                   other_divisions=len(ev) - len(fe),
                   division_steps=[e["step"] for e in fe],
                   left_stops=sum(bool(e.get("left_stops")) for e in fe),
                   max_active=max(r["active"] for r in (lateral_root_stats(f) for f in frames)),
                   events=ev)
    else:
        a, b = frames[0], frames[-1]
        ta = dict(zip(a["index"].tolist(), a["cell_type"].tolist()))
        tb = dict(zip(b["index"].tolist(), b["cell_type"].tolist()))
        rec["type_switches"] = sum(ta[i] != tb[i] for i in ta if i in tb)
        rec["switches_any_step"] = sum(
            int(np.sum(frames[k]["cell_type"] != frames[k - 1]["cell_type"]))
            for k in range(1, len(frames)) if len(frames[k]["cell_type"]) ==
            len(frames[k - 1]["cell_type"]))
    return rec


def _commit(path):
    try:
        return subprocess.run(["git", "-C", path, "rev-parse", "--short", "HEAD"], check=True,
                              capture_output=True, text=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


# ------------------------------------------------------------------ table
def table(paths):
    """Markdown table: per engine, mechanics and rule, mean +- sd over seeds of the final
    frame's statistics (and the division counts)."""
    recs = []
    for path in paths:
        with open(path) as f:
            recs += [json.loads(line) for line in f if line.strip()]
    groups = {}
    for r in recs:
        if "error" in r:
            continue
        groups.setdefault((r["model"], r["engine"], r["mechanics"], r.get("element_rule") or "-"),
                          []).append(r)
    rows = []
    for key, rs in sorted(groups.items()):
        fin = [r["final"] for r in rs]
        names = [k for k in fin[0]
                 if isinstance(fin[0][k], (int, float)) and k not in ("time", "step")]
        if key[0] == "lateral_root":
            names = ["cells", "founder_cells", "active", "stopped", "founder_area",
                     "founder_aspect", "founder_offset", "negative_area_cells", "stiff_elements"]
        cells = []
        for n in names:
            v = np.array([f[n] for f in fin], float)
            sd = v.std(ddof=1) if v.size > 1 else 0.0
            cells.append(f"{n} {v.mean():.3g} +- {sd:.2g}")
        extra = ""
        if key[0] == "lateral_root":
            extra = "; left daughter stopped in " + ", ".join(
                f"{r['left_stops']}/{r['founder_divisions']}" for r in rs)
            extra += "; first divisions at steps " + "; ".join(
                ",".join(map(str, r["division_steps"][:4])) for r in rs)
        else:
            extra = "; type switches " + ", ".join(str(r["type_switches"]) for r in rs)
        rows.append(f"| {' | '.join(key[1:])} | {len(rs)} (seeds "
                    f"{','.join(str(r['seed']) for r in rs)}) | {'; '.join(cells)}{extra} |")
    head = "| engine | mechanics | rule | runs | final frame (mean +- sd) |\n|---|---|---|---|---|"
    return head + "\n" + "\n".join(rows)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--prefix", help="benchmarks/virtualleaf.py's build (bin/VirtualLeaf)")
    p.add_argument("--table", nargs="+", metavar="JSONL", help="only print a table of results")
    p.add_argument("--model", choices=sorted(MODELS), default="lateral_root")
    p.add_argument("--seeds", default="1-3")
    p.add_argument("--steps", type=int, default=200)
    p.add_argument("--mechanics", default="elements")
    p.add_argument("--engines", default="virtualleaf,jaxleaf")
    p.add_argument("--element-rule", default=None,
                   help="jaxleaf's mechanics.element_rule (default: the scene's)")
    p.add_argument("--out", default=None, help="append JSON lines here")
    p.add_argument("--keep", default=None, help="keep VirtualLeaf's last XMLs (gzipped) here")
    a = p.parse_args(argv)
    if a.table:
        print(table(a.table))
        return 0
    for m in a.mechanics.split(","):
        if m not in MECHANICS:
            p.error(f"--mechanics: {m!r} is not one of {', '.join(MECHANICS)}")
    engines = a.engines.split(",")
    for e in engines:
        if e not in ("virtualleaf", "jaxleaf"):
            p.error(f"--engines: {e!r} is not virtualleaf or jaxleaf")
    if "virtualleaf" in engines and not a.prefix:
        p.error("--prefix is required for VirtualLeaf's runs")
    import jaxleaf

    jaxleaf.enable_x64()
    commits = {"jaxleaf_commit": _commit(REPO)}
    if a.prefix:
        commits["virtualleaf_commit"] = _commit(a.prefix)
    for m in a.mechanics.split(","):
        for seed in parse_seeds(a.seeds):
            for e in engines:
                if e == "jaxleaf" and MECHANICS[m][1] is None:
                    continue  # jaxleaf has no wall sliding
                base = {"model": a.model, "mechanics": m, "seed": seed,
                        "compatibility_level": MECHANICS[m][0]}
                load0 = os.getloadavg()[0]
                try:
                    if e == "virtualleaf":
                        frames, wall = run_virtualleaf(a.prefix, a.model, seed, m, a.steps,
                                                       a.keep)
                        rec = {"engine": "VirtualLeaf2021", **base, "element_rule": None}
                    else:
                        frames, wall, rule = run_jaxleaf(a.model, seed, m, a.steps,
                                                         a.element_rule)
                        rec = {"engine": "jaxleaf", **base, "effect": MECHANICS[m][1],
                               "element_rule": rule}
                    rec.update(record(a.model, frames), wall_s=round(wall, 1))
                except VirtualLeafFailed as err:  # recorded, not dropped
                    rec = {"engine": "VirtualLeaf2021", **base, "error": str(err)}
                rec.update(machine(), load_avg_1min_start=load0, **commits)
                line = json.dumps(rec)
                print(line[:300], flush=True)
                if a.out:
                    with open(a.out, "a") as f:
                        f.write(line + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
