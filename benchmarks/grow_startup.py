"""Where a new process's time goes in a single warm growth, engine against engine, side by side:
interpreter start-up, imports (jax's part apart), loading the exported programs, the growth's host
and device parts.

    python benchmarks/grow_startup.py --src BASE_SRC --src NEW_SRC [--cells 256] [--repeat 3]
        [--out results/FILE.jsonl]

Each engine (a source folder, e.g. a ``git archive`` of a commit) gets its own persistent cache;
a first, "cold" process per engine fills it, then ``--repeat`` rounds run every engine warm,
alternately, so they share the machine's load. A run is ``benchmarks/grow.py --cells N --json
--cache DIR --src SRC`` in a new process (Tutorial 1B from one cell). Before the growths, each
round also times ``python -c "import jaxleaf"`` per engine (the bare import).

One JSON line per run: engine, round, ``process_wall_s`` / ``process_cpu_s`` (the whole process,
as the user waits), grow.py's fields (``import_s``: from grow.py's first line to jaxleaf
imported, ``wall_s`` the growth, ``host_s`` / ``device_s`` its
parts, ``compile_s``, ``export_times`` where the engine has them: ``read_s`` reading the exported
modules, ``first_s`` their first calls, i.e. loading the compiled programs from the persistent
cache and one run each), ``startup_s`` = process wall - import_s - wall_s (the interpreter's own
start and exit, and grow.py's set-up), the growth's result hash (positions: bit-identity across
engines) and the 1-minute load average before and after.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import shutil
import subprocess
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))


def _cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def timed(cmd, env):
    load0 = os.getloadavg()[0]
    c0, t0 = _cpu(), time.perf_counter()
    p = subprocess.run(cmd, env=env, capture_output=True, text=True)
    wall, cpu = time.perf_counter() - t0, _cpu() - c0
    if p.returncode != 0:
        raise SystemExit(f"{cmd}: exit {p.returncode}: {p.stderr[-2000:]}")
    return p.stdout, dict(process_wall_s=round(wall, 3), process_cpu_s=round(cpu, 3),
                          load_before=round(load0, 2), load_after=round(os.getloadavg()[0], 2))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--src", action="append", required=True)
    p.add_argument("--label", action="append")
    p.add_argument("--cells", type=int, default=256)
    p.add_argument("--repeat", type=int, default=3)
    p.add_argument("--out")
    p.add_argument("--note", default="")
    a = p.parse_args(argv)
    labels = a.label or a.src
    tmp = tempfile.mkdtemp(prefix="jaxleaf-grow-startup-")
    host = f"{platform.machine()} {os.cpu_count()} cores"
    started = time.strftime("%Y-%m-%dT%H:%M:%S")

    def emit(row):
        row.update(run=started, machine=host, note=a.note, cells_target=a.cells,
                   command="python benchmarks/grow_startup.py " + " ".join(
                       sys.argv[1:] if argv is None else argv))
        line = json.dumps(row)
        print(line, flush=True)
        if a.out:
            with open(a.out, "a") as f:
                f.write(line + "\n")

    try:
        for rnd in ["cold"] + [f"warm {i + 1}" for i in range(a.repeat)]:
            for k, src in enumerate(a.src):
                env = dict(os.environ, PYTHONPATH=os.path.abspath(src), JAX_ENABLE_X64="1")
                env.pop("XLA_FLAGS", None)
                if rnd != "cold":
                    _, r = timed([sys.executable, "-c", "import jaxleaf"], env)
                    emit(dict(engine=labels[k], round=rnd, what="import jaxleaf", **r))
                cache = os.path.join(tmp, f"cache{k}")
                out, r = timed([sys.executable, os.path.join(HERE, "grow.py"), "--cells",
                                str(a.cells), "--json", "--cache", cache, "--src",
                                os.path.abspath(src)], env)
                j = json.loads(out.strip().splitlines()[-1])
                keep = ("cells", "nodes", "steps", "wall_s", "compile_s", "run_s", "cpu_s",
                        "host_s", "device_s", "import_s", "export_times",
                        "main_thread_cpu_s", "repacks", "mean_neighbours_interior",
                        "convexity")
                row = dict(engine=labels[k], round=rnd, what=f"grow 1 -> {a.cells} cells", **r,
                           **{x: j[x] for x in keep if x in j})
                if "import_s" in j:
                    row["startup_s"] = round(r["process_wall_s"] - j["import_s"] - j["wall_s"],
                                             3)
                # bit-identity across engines: the final tissue's statistics and sizes
                row["result"] = [j.get(x) for x in ("cells", "nodes", "steps", "sweeps",
                                                    "proposals", "convexity")]
                emit(row)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
