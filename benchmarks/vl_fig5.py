"""Fig. 5 (auxin-driven growth): where the auxin maxima sit, VirtualLeaf2021's own runs against
jaxleaf's.

    python benchmarks/vl_fig5.py build --prefix /tmp/vl-bench --dest /tmp/vl-fig5
    python benchmarks/vl_fig5.py virtualleaf --dest /tmp/vl-fig5 --variant shipped --seeds 1-3
                                 [--cells 150] [--stride 5] [--level 0] [--out FILE] [--keep DIR]
    python benchmarks/vl_fig5.py jaxleaf --seeds 1-3 [--cells 150] [--stride 5] [--out FILE]
    python benchmarks/vl_fig5.py --table benchmarks/results/vl_fig5.jsonl

The question: Fig. 5's slow tests asked (for seed 1) for a late phase in which the auxin maxima
sit in the outer half of the growing tissue and the centre is drained, and failed once the
growth loop took VirtualLeaf's step order (d8108ec). Does VirtualLeaf's own AuxinGrowth show it?
(Answer, results/vl_fig5.jsonl and benchmarks/README.md: in 5 of its 6 seeds; jaxleaf in 4 of
5; the tests now check that rate: tests/scene/test_scenes_chemistry.py
``test_fig5_late_phase_over_seeds_as_in_virtualleaf``.) This script runs VirtualLeaf on its
data/leaves/auxin_growth.xml (the file configs/leaves/auxin_growth.xml.gz is, and
configs/fig5_auxin_growth.toml starts from),
reads its XML output with :func:`jaxleaf.read_leafml` every ``--stride`` steps and computes the
tests' statistics on every frame (:func:`frame_stats`); ``jaxleaf`` does the same for the
jaxleaf on ``PYTHONPATH`` (run it with another checkout's ``src`` to compare commits).

``build`` copies a benchmark build of benchmarks/virtualleaf.py (``--prefix``) to ``--dest`` and
builds two copies of VirtualLeaf's AuxinGrowth plugin there (src/Models/AuxinGrowth/
auxingrowth.cpp), each ending the process (exit 0) in ``CellHouseKeeping`` once the tissue has
``VL_STOP_CELLS`` cells (VirtualLeaf's batch mode stops only at ``maxt``):

* ``libauxingrowthstop.so``: the plugin unchanged otherwise (``CellHouseKeeping`` sets a dividing
  cell's auxin to 0 before ``Divide``; ``OnDivide`` then shares that 0 by area);
* ``libauxingrowthsharestop.so``: without that ``SetChemical(0, 0)``, so ``OnDivide`` shares the
  parent's auxin between the daughters by area (jaxleaf's ``model.division_reset = 2``).

Variants of the VirtualLeaf run (``--variant``):

* ``shipped``: AuxinGrowth as VirtualLeaf ships it: auxin_growth.xml with its chemicals (auxin
  ~0.3, PIN 0.48 per cell, membrane PIN), ``leaf_tip_source`` 1e-4, auxin reset at division;
* ``fig5``: jaxleaf's Fig. 5 scene (configs/fig5_auxin_growth.toml): ``leaf_tip_source`` 5e-4,
  no auxin, a PIN stock of 1 per cell and no membrane PIN at the start (jaxleaf's
  ``initial_conditions``), auxin shared at division (the ``share`` plugin).

Both run with ``rseed`` = the seed and ``compatibility_level`` ``--level`` (default 0: VirtualLeaf
2011's classic mechanics, which jaxleaf's ``wall_springs`` scene runs; auxin_growth.xml names no
level, so VirtualLeaf2021 would use 0xFFFF, its enhanced mechanics with wall sliding).
VirtualLeaf's ``TimeStep`` (src/GUI/VirtualLeaf.cpp) advances ``Mesh::time`` by ``rd_dt`` (10) per
relaxed step, from the file's ``simtime`` 11660; ``xml_storage_stride`` = 10 x ``--stride`` makes
``MainBase::Plot`` write ``leaf.TTTTTT.xml`` every ``--stride`` relaxed steps (and a PNG every
step: batch mode always draws). ``step`` in the records is (time - 11660) / 10.

The statistics (as the slow tests compute them): cell centres are vertex means; ``rn`` is a
cell's distance from the area-weighted tissue centre over the mean of the margin cells'; the
inner cells are ``rn < 0.5``; ``enrich`` is the inner cells' auxin share over their cell share
(1 = no enrichment); ``rn_max`` is ``rn`` of the cell holding the auxin maximum; ``depth`` is
the graph distance from the margin (0 = a margin cell). Seeds of the two engines are different
random streams: compare over seeds, not run by run.
"""

from __future__ import annotations

import argparse
import glob
import gzip
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time

import numpy as np

STOP_GUARD = ('  if (getenv("VL_STOP_CELLS")'
              ' && CellBase::NCells() >= atoi(getenv("VL_STOP_CELLS"))) exit(0);'
              '  // jaxleaf vl_fig5: stop at N cells\n')
RESET = "      c->SetChemical(0,0);\n"  # CellHouseKeeping: a dividing cell's auxin to 0
PLUGINS = {"AuxinGrowthStop": False, "AuxinGrowthShareStop": True}  # name: without RESET
VARIANTS = {"shipped": "libauxingrowthstop.so", "fig5": "libauxingrowthsharestop.so"}
T0, RD_DT = 11660, 10  # auxin_growth.xml's simtime; its rd_dt (time per relaxed step)


# ------------------------------------------------------------------------------- building
def build(prefix, dest, jobs=2):
    """Copy the benchmark build ``prefix`` to ``dest`` and build the two stopping plugins."""
    if not os.path.exists(os.path.join(prefix, "bin", "VirtualLeaf")):
        raise SystemExit(f"{prefix}: no bin/VirtualLeaf (build it with benchmarks/virtualleaf.py)")
    if os.path.exists(dest):
        shutil.rmtree(dest)
    shutil.copytree(prefix, dest, symlinks=True)
    models = os.path.join(dest, "src", "Models")
    env = dict(os.environ, QT_SELECT="qt5")
    for name, share in PLUGINS.items():
        d = os.path.join(models, name)
        shutil.copytree(os.path.join(models, "AuxinGrowth"), d)
        for pat in ("*.o", "moc_*", "Makefile"):  # the copied build's objects
            for f in glob.glob(os.path.join(d, pat)):
                os.remove(f)
        with open(os.path.join(d, "AuxinGrowth.pro")) as f:
            pro = f.read()
        os.remove(os.path.join(d, "AuxinGrowth.pro"))
        for old, new in (("TARGET = auxingrowth", f"TARGET = {name.lower()}"),
                         ("HEADERS = $${TARGET}.h", "HEADERS = auxingrowth.h"),
                         ("SOURCES = $${TARGET}.cpp", "SOURCES = auxingrowth.cpp")):
            if old not in pro:
                raise SystemExit(f"{d}: AuxinGrowth.pro has no {old!r}")
            pro = pro.replace(old, new)
        with open(os.path.join(d, f"{name}.pro"), "w") as f:
            f.write(pro)
        cpp = os.path.join(d, "auxingrowth.cpp")
        with open(cpp) as f:
            src = f.read()
        head = "void AuxinGrowthPlugin::CellHouseKeeping(CellBase *c)\n{\n"
        if src.count(head) != 1 or src.count(RESET) != 1:
            raise SystemExit(f"{cpp}: CellHouseKeeping is not the one this script knows")
        src = src.replace(head, head + STOP_GUARD)
        if share:
            src = src.replace(RESET, "")
        with open(cpp, "w") as f:
            f.write("#include <cstdlib>\n" + src)
        subprocess.run(["qmake", "CONFIG+=release", f"{name}.pro"], cwd=d, check=True, env=env)
        subprocess.run(["make", f"-j{jobs}"], cwd=d, check=True, env=env,
                       stdout=subprocess.DEVNULL)
    for lib in VARIANTS.values():
        print(os.path.join(dest, "bin", "models", lib))


# ------------------------------------------------------------------------------- statistics
def frame_stats(t) -> dict:
    """The slow tests' statistics of one tissue (host :class:`jaxleaf.Tissue` with auxin in
    ``chem[:, 0]``): see the module docstring. Pure numpy on ``t.cells`` / ``t.pos`` /
    ``t.chem`` so that it runs on any jaxleaf version and on VirtualLeaf's files alike."""
    rings = [np.asarray(r) for r in t.cells]
    pos = np.asarray(t.pos, float)
    c = np.asarray(t.chem, float)[: len(rings), 0]
    owner = {}
    for i, r in enumerate(rings):
        for a, b in zip(r, np.roll(r, -1)):
            owner[(int(a), int(b))] = i
    n = len(rings)
    margin = np.zeros(n, bool)
    nb = [set() for _ in range(n)]
    for (a, b), i in owner.items():
        j = owner.get((b, a))
        if j is None:
            margin[i] = True
        elif j != i:
            nb[i].add(j)
    depth = np.where(margin, 0, -1)
    front, k = list(np.nonzero(margin)[0]), 0
    while front:
        k += 1
        front = [j for i in front for j in nb[i] if depth[j] < 0]
        depth[front] = k
    area = np.array([0.5 * abs(np.dot(pos[r, 0], np.roll(pos[r, 1], -1))
                               - np.dot(pos[r, 1], np.roll(pos[r, 0], -1))) for r in rings])
    cen = np.array([pos[r].mean(axis=0) for r in rings])
    rad = np.hypot(*(cen - (cen * area[:, None]).sum(0) / area.sum()).T)
    rn = rad / rad[margin].mean()
    inner = rn < 0.5
    enrich = round(float((c[inner].sum() / c.sum()) / inner.mean()), 4) \
        if inner.any() and c.sum() > 0 else None
    imax = int(np.argmax(c))
    maxima = [i for i in range(n) if all(c[i] > c[j] for j in nb[i])]
    big = [i for i in maxima if c[i] > 0.5 * c.max()]
    hull = _hull_area(pos[np.unique(np.concatenate(rings))])
    return {"n": n, "enrich": enrich, "rn_max": round(float(rn[imax]), 4),
            "margin_max": bool(margin[imax]), "depth_max": int(depth[imax]),
            "max_depth": int(depth.max()), "n_big": len(big),
            "big_outer": bool(big) and all(rn[i] > 0.5 for i in big),
            "convexity": round(float(area.sum() / hull), 4),
            "c_max": round(float(c.max()), 4), "c_mean": round(float(c.mean()), 4)}


def _hull_area(p):
    """Area of the convex hull of points ``p`` (Andrew's monotone chain, shoelace)."""
    p = sorted(map(tuple, np.asarray(p, float)))

    def half(pts):
        h = []
        for q in pts:
            while len(h) >= 2 and ((h[-1][0] - h[-2][0]) * (q[1] - h[-2][1])
                                   - (h[-1][1] - h[-2][1]) * (q[0] - h[-2][0])) <= 0:
                h.pop()
            h.append(q)
        return h[:-1]

    h = np.array(half(p) + half(p[::-1]))
    return 0.5 * abs(np.dot(h[:, 0], np.roll(h[:, 1], -1)) - np.dot(h[:, 1], np.roll(h[:, 0], -1)))


def summarize(frames) -> dict:
    """The phases the slow tests look at, from one run's frames (``frame_stats`` records).

    early: 8 < n <= 20 with an interior cell; late90: n >= 90 (test_models); late100: n >= 100
    (test_scenes_chemistry); end: the last frame. ``*_enrich`` are means over the frames,
    ``*_outer`` the fraction of frames whose maximum is at ``rn > 0.5``."""
    def mean(xs):
        xs = [x for x in xs if x is not None]
        return round(float(np.mean(xs)), 4) if xs else None

    out = {}
    early = [f for f in frames if 8 < f["n"] <= 20 and f["max_depth"] > 0]
    out.update(early_frames=len(early), early_enrich=mean(f["enrich"] for f in early),
               early_interior_max=mean(not f["margin_max"] for f in early))
    for name, lo in (("late90", 90), ("late100", 100)):
        late = [f for f in frames if f["n"] >= lo]
        out.update({f"{name}_frames": len(late), f"{name}_enrich": mean(f["enrich"] for f in late),
                    f"{name}_outer": mean(f["rn_max"] > 0.5 for f in late),
                    f"{name}_margin_max": mean(f["margin_max"] for f in late)})
    end = frames[-1]
    out.update(end_n=end["n"], end_n_big=end["n_big"], end_big_outer=end["big_outer"],
               end_convexity=end["convexity"], end_max_depth=end["max_depth"])
    return out


# ------------------------------------------------------------------------------- VirtualLeaf
def _setpar(xml, name, val):
    pat = re.compile(rf'(<par name="{name}" val=")[^"]*(")')
    if pat.search(xml):
        return pat.sub(rf"\g<1>{val}\g<2>", xml, count=1)
    return xml.replace("<parameter>", f'<parameter>\n    <par name="{name}" val="{val}"/>', 1)


def leaf_xml(xml, variant, seed, level, stride, datadir):
    """The text of auxin_growth.xml (``xml``) set up for one run (see the module docstring)."""
    for name, val in (("rseed", seed), ("compatibility_level", level), ("maxt", "1e9"),
                      ("xml_storage_stride", RD_DT * stride), ("datadir", datadir)):
        xml = _setpar(xml, name, val)
    if variant == "fig5":
        xml = _setpar(xml, "leaf_tip_source", 5e-4)
        # jaxleaf's initial_conditions: no auxin, PIN stock initval[1] = 1, no membrane PIN
        cells, sep, rest = xml.partition("<boundary_polygon")  # its chem list is not a cell's
        cells, n = re.subn(r'<chem n="2">\s*<val v="[^"]*"/>\s*<val v="[^"]*"/>\s*</chem>',
                           '<chem n="2">\n        <val v="0"/>\n        <val v="1"/>\n      '
                           '</chem>', cells)
        xml = cells + sep + rest
        if n != 4:
            raise SystemExit(f"auxin_growth.xml: {n} cell chemical lists, expected 4")
        xml, n = re.subn(r"<transporters([12])>.*?</transporters\1>",
                         lambda m: re.sub(r'v="[^"]*"', 'v="0"', m.group(0)), xml, flags=re.S)
        if n != 18:
            raise SystemExit(f"auxin_growth.xml: {n} transporter lists, expected 18 (9 walls)")
    return xml


def run_virtualleaf(dest, variant, seed, cells, stride=5, level=0, keep=None):
    """One VirtualLeaf run to ``cells`` cells; returns its record (frames and summary)."""
    import jaxleaf

    exe = os.path.join(dest, "bin", "VirtualLeaf")
    plugin = VARIANTS[variant]
    if not os.path.exists(os.path.join(dest, "bin", "models", plugin)):
        raise SystemExit(f"{dest}: no bin/models/{plugin} (run: vl_fig5.py build)")
    work = tempfile.mkdtemp(prefix="vl-fig5-")
    try:
        data = os.path.join(work, "out")
        os.makedirs(data)
        with open(os.path.join(dest, "data", "leaves", "auxin_growth.xml")) as f:
            xml = leaf_xml(f.read(), variant, seed, level, stride, data)
        leaf = os.path.join(work, "leaf.xml")
        with open(leaf, "w") as f:
            f.write(xml)
        env = dict(os.environ, QT_QPA_PLATFORM="offscreen", VL_STOP_CELLS=str(cells))
        env.pop("VL_NO_OUTPUT", None)
        t0 = time.perf_counter()
        r = subprocess.run([exe, "-b", "-m", plugin, "-l", leaf], cwd=work, env=env,
                           stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        wall = time.perf_counter() - t0
        if r.returncode != 0:
            err = r.stderr.strip().splitlines()
            raise SystemExit(f"VirtualLeaf {variant} seed {seed}: exited {r.returncode}: "
                             f"{' / '.join(err[-2:])}")
        xmls = sorted(glob.glob(os.path.join(data, "leaf.[0-9]*.xml")))
        if not xmls:
            raise SystemExit(f"VirtualLeaf {variant} seed {seed}: wrote no leaf.TTTTTT.xml")
        frames = []
        for x in xmls:
            step = (int(os.path.basename(x).split(".")[1]) - T0) // RD_DT
            try:
                t = jaxleaf.read_leafml(x)
            except Exception as e:  # wall sliding (level & 3) leaves <walls> the reader refuses
                sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
                from vl_stats import read_cells
                t, _ = read_cells(x)
                del e
            frames.append({"step": step, **frame_stats(t)})
        if keep:
            os.makedirs(keep, exist_ok=True)
            with open(xmls[-1], "rb") as f, gzip.open(os.path.join(
                    keep, f"vl_fig5_{variant}_seed{seed}_{cells}.xml.gz"), "wb") as g:
                shutil.copyfileobj(f, g)
        return {"engine": "VirtualLeaf2021", "variant": variant, "plugin": plugin,
                "compatibility_level": level, "seed": seed, "cells": cells, "stride": stride,
                "wall_s": round(wall, 1), **summarize(frames), "frames": frames}
    finally:
        shutil.rmtree(work, ignore_errors=True)


# ------------------------------------------------------------------------------- jaxleaf
def run_jaxleaf(seed, cells, stride=5, config=None, sets=()):
    """jaxleaf's Fig. 5 scene (``config``: default configs/fig5_auxin_growth.toml of the jaxleaf
    tree being imported) to ``cells`` cells, the statistics every ``stride`` steps."""
    import warnings

    import jaxleaf

    src = os.path.dirname(os.path.dirname(os.path.abspath(jaxleaf.__file__)))
    repo = os.path.dirname(src)
    config = config or os.path.join(repo, "configs", "fig5_auxin_growth.toml")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the leaf file's unknown VirtualLeaf parameters
        scene = jaxleaf.load_scene(config, sets=[f"run.seed={seed}", *sets])
    sim = scene.simulation()
    frames = []

    def record(s, rec):
        t = s.tissue
        if t.step % stride == 0:
            frames.append({"step": int(t.step), **frame_stats(t)})

    t0 = time.perf_counter()
    sim.run(5000, max_cells=cells, callback=record)
    wall = time.perf_counter() - t0
    if not frames or frames[-1]["step"] != sim.tissue.step:
        frames.append({"step": int(sim.tissue.step), **frame_stats(sim.tissue)})
    try:
        commit = subprocess.run(["git", "-C", repo, "rev-parse", "--short", "HEAD"],
                                capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        commit = None
    return {"engine": "jaxleaf", "commit": commit, "variant": "fig5", "sets": list(sets),
            "seed": seed, "cells": cells, "stride": stride, "wall_s": round(wall, 1),
            **summarize(frames), "frames": frames}


# ------------------------------------------------------------------------------- output
COLUMNS = ("early_enrich", "early_interior_max", "late90_enrich", "late90_outer",
           "late90_margin_max", "late100_enrich", "late100_outer", "end_n", "end_n_big",
           "end_big_outer", "end_convexity")


def table(path):
    """One row per run of a results file."""
    with open(path) as f:
        recs = [json.loads(line) for line in f if line.strip()]
    print("engine          variant  lvl seed " + " ".join(f"{c[:12]:>12}" for c in COLUMNS))
    notes = []
    for r in recs:
        who = r["engine"] if r["engine"] != "jaxleaf" else f"jaxleaf@{r.get('commit')}"
        if r.get("label"):
            notes.append(r["label"])
            who = f"{who[:12]}[{len(notes)}]"
        lvl = r.get("compatibility_level", "-")
        print(f"{who:15s} {r['variant']:8s} {lvl!s:>3} {r['seed']:4d} "
              + " ".join(f"{_fmt(r.get(c)):>12}" for c in COLUMNS))
    for i, note in enumerate(notes, 1):
        print(f"[{i}] {note}")


def _fmt(v):
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "no"
    return f"{v:.3g}" if isinstance(v, float) else str(v)


def _seeds(text):
    out = []
    for part in text.split(","):
        a, _, b = part.partition("-")
        out.extend(range(int(a), int(b or a) + 1))
    return out


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("what", nargs="?", choices=("build", "virtualleaf", "jaxleaf"))
    p.add_argument("--prefix", default="/tmp/vl-bench", help="benchmark build (virtualleaf.py)")
    p.add_argument("--dest", default="/tmp/vl-fig5", help="copy with the stopping plugins")
    p.add_argument("--variant", default="shipped", choices=tuple(VARIANTS))
    p.add_argument("--seeds", default="1", type=_seeds)
    p.add_argument("--cells", default=150, type=int)
    p.add_argument("--stride", default=5, type=int, help="steps between frames")
    p.add_argument("--level", default=0, type=lambda s: int(s, 0),
                   help="VirtualLeaf compatibility_level (0 classic; 0xFFFF its default)")
    p.add_argument("--set", dest="sets", action="append", default=[],
                   help="jaxleaf: a --set override of the scene (repeatable)")
    p.add_argument("--label", default=None, help="a note stored in each record (e.g. what a "
                   "jaxleaf tree was changed for an experiment)")
    p.add_argument("--out", default=None, help="append one JSON line per run here")
    p.add_argument("--keep", default=None, help="VirtualLeaf: keep the last XML (gzipped) here")
    p.add_argument("--table", default=None, help="print a results file as a table")
    a = p.parse_args(argv)
    if a.table:
        return table(a.table)
    if a.what is None:
        p.error("say build, virtualleaf or jaxleaf (or --table FILE)")
    if a.what == "build":
        return build(a.prefix, a.dest)
    if a.what == "jaxleaf":
        import jaxleaf
        if hasattr(jaxleaf, "enable_x64"):  # older trees enable float64 on import
            jaxleaf.enable_x64()
    for seed in a.seeds:
        if a.what == "virtualleaf":
            rec = run_virtualleaf(a.dest, a.variant, seed, a.cells, a.stride, a.level, a.keep)
        else:
            rec = run_jaxleaf(seed, a.cells, a.stride, sets=a.sets)
        if a.label:
            rec["label"] = a.label
        rec["load"] = round(os.getloadavg()[0], 2)
        rec["date"] = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
        line = json.dumps(rec)
        print(json.dumps({k: v for k, v in rec.items() if k != "frames"}), flush=True)
        if a.out:
            with open(a.out, "a") as f:
                f.write(line + "\n")


if __name__ == "__main__":
    main()
