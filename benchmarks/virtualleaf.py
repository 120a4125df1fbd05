"""Build and time VirtualLeaf2021 itself, for side-by-side figures against jaxleaf.

    python benchmarks/virtualleaf.py build --source VL_CHECKOUT --prefix /tmp/vl-bench
    python benchmarks/virtualleaf.py grow --prefix /tmp/vl-bench --cells 256 [--seed 1] [--json]
    python benchmarks/virtualleaf.py screen --prefix /tmp/vl-bench [--members 32] [--cells 128]
                                    [--workers 2] [--json]
    python benchmarks/virtualleaf.py grow-vs-jaxleaf --prefix /tmp/vl-bench --cells 256 [--repeat 3]

VirtualLeaf's source is not part of jaxleaf: ``build`` takes a checkout of
github.com/rmerks/VirtualLeaf2021 (any clone), copies it to ``--prefix`` and makes two changes
there before ``qmake CONFIG+=release && make`` (Debian packages: qtbase5-dev libqt5svg5-dev
qttools5-dev-tools libxml2-dev zlib1g-dev):

1. ``MainBase::Plot`` (src/GUI/VirtualLeaf.cpp) returns at once when the environment has
   ``VL_NO_OUTPUT``: in batch mode (``-b``) it otherwise draws the tissue and writes a
   1024x768 PNG after every relaxed step and an XML + PDF every ``xml_storage_stride`` steps.
   jaxleaf's timed runs write nothing either.
2. A copy of the Tutorial 1B plugin (src/Models/Tutorial1B, built as ``libtutorial1Bstop.so``)
   whose cell housekeeping first ends the process (exit status 0) once the tissue has
   ``VL_STOP_CELLS`` cells (``CellBase::NCells()``); otherwise it is Tutorial 1B unchanged (growth
   by ``cell_expansion_rate``, division at ``rel_cell_div_threshold`` x base area). VirtualLeaf's
   batch mode has no cell-count stop of its own (it runs until ``maxt``).

Runs: VirtualLeaf's own ``data/leaves/tutorial1_init.xml`` (one cell, Tutorial 1B's parameters)
with ``rseed`` = the seed, ``rel_perimeter_stiffness`` as given, ``compatibility_level`` 0
(VirtualLeaf 2011's classic mechanics, what jaxleaf's Fig. 2 scenes run), ``maxt`` 1e9, run as
``VirtualLeaf -b -m libtutorial1Bstop.so -l leaf.xml`` with ``QT_QPA_PLATFORM=offscreen``.
``wall_s`` is the process's wall time (start, file read, growth, exit), ``cpu_s`` its CPU time.
``screen`` is the speed issue's 32-member Fig. 2A/B screen (rel_perimeter_stiffness 0.5 / 1 /
1.5 / 2 x seeds 1-8, one cell -> ``--cells``), ``--workers`` processes at a time: what a user runs
instead of ``jaxleaf screen``. benchmarks/screen.py ``--what vs-virtualleaf --virtualleaf PREFIX``
runs it alternately with jaxleaf's screens, so both share the machine's load.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor

PLOT_GUARD = '  if (getenv("VL_NO_OUTPUT")) return;  // jaxleaf benchmark: no drawing, no files\n'
STOP_GUARD = ('  if (getenv("VL_STOP_CELLS")'
              ' && CellBase::NCells() >= atoi(getenv("VL_STOP_CELLS"))) exit(0);'
              '  // jaxleaf benchmark: stop at N cells\n')


def _insert_after(path, pattern, text):
    """Insert ``text`` after the first line matching ``pattern`` and the ``{`` opening its body."""
    with open(path) as f:
        lines = f.readlines()
    for i, line in enumerate(lines):
        if re.search(pattern, line):
            j = i if "{" in line else i + 1
            if "{" not in lines[j]:
                raise SystemExit(f"{path}: no '{{' after the line matching {pattern!r}")
            lines.insert(j + 1, text)
            break
    else:
        raise SystemExit(f"{path}: no line matches {pattern!r}")
    with open(path, "w") as f:
        f.writelines(lines)


def build(source, prefix, jobs=2):
    """Copy VirtualLeaf's checkout ``source`` to ``prefix``, make the two changes, build it."""
    if os.path.exists(prefix):
        shutil.rmtree(prefix)
    subprocess.run(["git", "clone", "-q", source, prefix], check=True)
    src = os.path.join(prefix, "src")
    gui = os.path.join(src, "GUI", "VirtualLeaf.cpp")
    _insert_after(gui, r"^void MainBase::Plot\(", PLOT_GUARD)
    stop = os.path.join(src, "Models", "Tutorial1Bstop")
    shutil.copytree(os.path.join(src, "Models", "Tutorial1B"), stop)
    pro = os.path.join(stop, "Tutorial1B.pro")
    with open(pro) as f:
        text = f.read()
    text = text.replace("TARGET = tutorial1B", "TARGET = tutorial1Bstop")
    text = text.replace("HEADERS = $${TARGET}.h", "HEADERS = tutorial1B.h")
    text = text.replace("SOURCES = $${TARGET}.cpp", "SOURCES = tutorial1B.cpp")
    os.remove(pro)
    with open(os.path.join(stop, "Tutorial1Bstop.pro"), "w") as f:
        f.write(text)
    cpp = os.path.join(stop, "tutorial1B.cpp")
    _insert_after(cpp, r"::CellHouseKeeping\(", STOP_GUARD)
    with open(cpp) as f:
        body = f.read()
    with open(cpp, "w") as f:
        f.write("#include <cstdlib>\n" + body)
    with open(os.path.join(src, "Models", "Models.pro"), "a") as f:
        f.write("\nSUBDIRS += Tutorial1Bstop\n")
    env = dict(os.environ, QT_SELECT="qt5")
    subprocess.run(["qmake", "CONFIG+=release"], cwd=src, check=True, env=env)
    subprocess.run(["make", f"-j{jobs}"], cwd=src, check=True, env=env,
                   stdout=subprocess.DEVNULL)
    return binary(prefix)


def binary(prefix):
    exe = os.path.join(prefix, "bin", "VirtualLeaf")
    plugin = os.path.join(prefix, "bin", "models", "libtutorial1Bstop.so")
    for p in (exe, plugin):
        if not os.path.exists(p):
            raise SystemExit(f"{p}: missing (run `benchmarks/virtualleaf.py build` first)")
    return exe, plugin


def leaf_file(prefix, dest, seed, stiffness):
    """tutorial1_init.xml with the run's seed, margin stiffness and classic mechanics."""
    with open(os.path.join(prefix, "data", "leaves", "tutorial1_init.xml")) as f:
        xml = f.read()

    def setpar(xml, name, val):
        pat = re.compile(rf'(<par name="{name}" val=")[^"]*(")')
        if pat.search(xml):
            return pat.sub(rf"\g<1>{val}\g<2>", xml, count=1)
        return xml.replace("<parameter>", f'<parameter>\n  <par name="{name}" val="{val}"/>', 1)

    for name, val in (("rseed", seed), ("rel_perimeter_stiffness", stiffness),
                      ("compatibility_level", 0), ("maxt", "1e9"),
                      ("datadir", os.path.dirname(dest))):
        xml = setpar(xml, name, val)
    with open(dest, "w") as f:
        f.write(xml)
    return dest


class VirtualLeafFailed(RuntimeError):
    """A VirtualLeaf run that ended with a non-zero status (it aborts on an exception)."""

    def __init__(self, wall, status, message):
        super().__init__(f"VirtualLeaf exited {status} after {wall:.1f} s: {message}")
        self.wall, self.status, self.message = wall, status, message


def run_one(prefix, cells, seed=1, stiffness=2.0, workdir=None):
    """One VirtualLeaf process growing Tutorial 1B from one cell to ``cells`` cells."""
    _, plugin = binary(prefix)
    work = tempfile.mkdtemp(prefix="vl-run-", dir=workdir)
    try:
        leaf = leaf_file(prefix, os.path.join(work, "leaf.xml"), seed, stiffness)
        return run_batch(prefix, os.path.basename(plugin), leaf,
                         env={"VL_NO_OUTPUT": "1", "VL_STOP_CELLS": str(cells)})
    finally:
        shutil.rmtree(work, ignore_errors=True)


def run_batch(prefix, plugin, leaf, env=None, output=False):
    """Run ``VirtualLeaf -b -m PLUGIN -l LEAF`` headless (``QT_QPA_PLATFORM=offscreen``) in
    ``leaf``'s folder; returns the process's wall time (s). ``plugin`` is a library's file name
    in ``PREFIX/bin/models`` (VirtualLeaf refuses a path). ``env``: extra environment
    (``VL_NO_OUTPUT``, ``VL_STOP_CELLS`` of the benchmark build); with ``output`` any
    ``VL_NO_OUTPUT`` of the caller's environment is dropped, so ``MainBase::Plot`` writes
    ``leaf.NNNNNN.xml`` (every ``xml_storage_stride``) and a PNG every relaxed step into the
    file's ``datadir``. Raises :class:`VirtualLeafFailed` on a non-zero exit status (VirtualLeaf
    aborts on an exception in batch mode)."""
    exe = os.path.join(prefix, "bin", "VirtualLeaf")
    lib = os.path.join(prefix, "bin", "models", plugin)
    for p in (exe, lib):
        if not os.path.exists(p):
            raise SystemExit(f"{p}: missing (run `benchmarks/virtualleaf.py build` first)")
    full = dict(os.environ, QT_QPA_PLATFORM="offscreen", **(env or {}))
    if output:
        full.pop("VL_NO_OUTPUT", None)
    t0 = time.perf_counter()
    r = subprocess.run([exe, "-b", "-m", plugin, "-l", os.path.abspath(leaf)],
                       cwd=os.path.dirname(os.path.abspath(leaf)), env=full,
                       stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    wall = time.perf_counter() - t0
    if r.returncode != 0:
        err = r.stderr.strip().splitlines()
        raise VirtualLeafFailed(wall, r.returncode, " / ".join(err[-2:]))
    return wall


def set_pars(xml, pars, where="leaf file"):
    """``xml`` (LeafML text) with its ``<par>`` values replaced: ``pars`` maps a parameter name to
    its new value. Both attribute orders occur in VirtualLeaf's files (``name`` first in
    tutorial1_init.xml, ``val`` first in lateralRoot.xml). A name the file lacks raises
    SystemExit naming it (VirtualLeaf would take its default: nothing is added silently)."""
    for name, val in pars.items():
        pats = (re.compile(rf'(<par name="{re.escape(name)}" val=")[^"]*(")'),
                re.compile(rf'(<par val=")[^"]*(" name="{re.escape(name)}")'))
        for pat in pats:
            if pat.search(xml):
                xml = pat.sub(rf"\g<1>{val}\g<2>", xml, count=1)
                break
        else:
            raise SystemExit(f"{where}: no parameter {name!r}")
    return xml


def _children_cpu():
    u = resource.getrusage(resource.RUSAGE_CHILDREN)
    return u.ru_utime + u.ru_stime


def grow(prefix, cells, seed=1, stiffness=2.0):
    c0 = _children_cpu()
    wall = run_one(prefix, cells, seed, stiffness)
    return {"engine": "VirtualLeaf2021", "workload": f"1 -> {cells} cells (Tutorial 1B)",
            "cells": cells, "seed": seed, "rel_perimeter_stiffness": stiffness,
            "wall_s": wall, "cpu_s": _children_cpu() - c0}


def screen(prefix, members=32, cells=128, workers=2):
    """The speed issue's Fig. 2A/B screen as plain VirtualLeaf runs, ``workers`` at a time."""
    seeds = list(range(1, members // 4 + 1))
    jobs = [(s, k) for k in (0.5, 1.0, 1.5, 2.0) for s in seeds]
    c0 = _children_cpu()
    t0 = time.perf_counter()
    failed = []

    def member(job):
        try:
            return run_one(prefix, cells, job[0], job[1])
        except VirtualLeafFailed as e:  # counted and named: a crashed member ends early
            failed.append({"seed": job[0], "rel_perimeter_stiffness": job[1],
                           "after_s": e.wall, "error": e.message})
            return e.wall

    with ThreadPoolExecutor(workers) as ex:
        runs = list(ex.map(member, jobs))
    wall = time.perf_counter() - t0
    return {"engine": "VirtualLeaf2021", "workload": f"screen (Fig. 2A/B, {len(jobs)} members)",
            "cells": cells, "members": len(jobs), "mode": f"{workers} at a time",
            "wall_s": wall, "cpu_s": _children_cpu() - c0,
            "run_s_median": sorted(runs)[len(runs) // 2], "failed": failed}


def grow_side_by_side(prefix, cells, repeat=3, seed=1, emit=print):
    """VirtualLeaf and jaxleaf (benchmarks/grow.py in a new process, each repeat, sharing one
    compilation / export cache that a first, reported "cold" process fills) growing the same
    Tutorial 1B tissue to ``cells`` cells, alternately, so both share the machine's load."""
    here = os.path.dirname(os.path.abspath(__file__))
    cache = tempfile.mkdtemp(prefix="jaxleaf-vl-cache-")
    try:
        for k in range(repeat + 1):
            rec = grow(prefix, cells, seed)
            rec.update(machine(), repeat=k)
            emit(rec)
            c0 = _children_cpu()
            t0 = time.perf_counter()
            out = subprocess.run([sys.executable, os.path.join(here, "grow.py"), "--cells",
                                  str(cells), "--seed", str(seed), "--json", "--cache", cache],
                                 check=True, capture_output=True, text=True).stdout
            wall = time.perf_counter() - t0
            j = json.loads(out.strip().splitlines()[-1])
            rec = {"engine": "jaxleaf", "workload": f"1 -> {cells} cells (Tutorial 1B)",
                   "cells": j["cells"], "seed": seed, "cache": "cold" if k == 0 else "warm",
                   "process_wall_s": wall, "process_cpu_s": _children_cpu() - c0,
                   **{key: j[key] for key in ("wall_s", "compile_s", "run_s", "host_s",
                                               "device_s", "cpu_s") if key in j}}
            rec.update(machine(), repeat=k)
            emit(rec)
    finally:
        shutil.rmtree(cache, ignore_errors=True)


def parse_seeds(text):
    """``"1-3,7"`` -> ``[1, 2, 3, 7]`` (the ``--seeds`` argument of the VirtualLeaf scripts)."""
    out = []
    for part in text.split(","):
        a, _, b = part.partition("-")
        out.extend(range(int(a), int(b or a) + 1))
    return out


def machine():
    return {"machine": f"{os.uname().machine} {os.cpu_count()} cores",
            "load_avg_1min": os.getloadavg()[0]}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("what", choices=["build", "grow", "screen", "grow-vs-jaxleaf"])
    p.add_argument("--source", help="build: a VirtualLeaf2021 checkout")
    p.add_argument("--prefix", required=True, help="where the benchmark build lives")
    p.add_argument("--cells", type=int, default=None)
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--stiffness", type=float, default=2.0)
    p.add_argument("--members", type=int, default=32)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--repeat", type=int, default=1)
    p.add_argument("--json", action="store_true")
    a = p.parse_args(argv)
    if a.what == "build":
        if not a.source:
            p.error("build needs --source")
        print(build(a.source, a.prefix))
        return 0
    if a.what == "grow-vs-jaxleaf":
        grow_side_by_side(a.prefix, a.cells or 256, a.repeat, a.seed,
                          emit=lambda r: print(json.dumps(r), flush=True))
        return 0
    for _ in range(a.repeat):
        if a.what == "grow":
            rec = grow(a.prefix, a.cells or 256, a.seed, a.stiffness)
        else:
            rec = screen(a.prefix, a.members, a.cells or 128, a.workers)
        rec.update(machine())
        print(json.dumps(rec) if a.json else
              f"{rec['workload']}: {rec['wall_s']:.2f} s wall, {rec['cpu_s']:.2f} s CPU")
    return 0


if __name__ == "__main__":
    sys.exit(main())
