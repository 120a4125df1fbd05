"""A small screen's warm rerun, engine against engine, side by side: where a new ``jaxleaf screen``
process spends its wall time once the persistent caches are filled, and whether a change pays.

    python benchmarks/screen_warm.py --src BASE_SRC --src NEW_SRC [--members 8] [--cells 64]
        [--repeat 3] [--scheduler none|local:2] [--profile DIR] [--out results/FILE.jsonl]

The screen is the speed issue's Fig. 2A/B family (``configs/fig2a_stiff_margin.toml``, margin
stiffness 0.5 / 1 / 1.5 / 2 x seeds 1 ..), ``--members`` members, one cell -> ``--cells`` cells,
written as :func:`screen.vs_virtualleaf` writes it. Each engine (a source folder, e.g. a ``git
archive`` of a commit: a key over the source of a checkout being edited would change between
processes) gets its own persistent cache folder; every engine runs once cold (fills it), then
``--repeat`` rounds run every engine warm, alternately, so they share the machine's load
(``--cache-root`` keeps the caches for a later ``--no-cold`` run).

Each run is a new process ``python -c <child> screen FILE --out DIR --quiet --no-plot
[--scheduler S]``: the child times its imports, the screen, JAX's compile events (trace, lower,
backend compile or cache load; in this process only, so not a Dask worker's) and its CPU time,
and writes them as JSON. ``--scheduler none`` (default) runs the batches in the child process on
one XLA CPU device (``XLA_FLAGS=--xla_force_host_platform_device_count=1``, as a Dask worker has),
pinned to one core like a ``local:N`` worker; ``local:2`` is the issue's configuration (compile
events then happen in the workers and are not seen). ``--profile DIR`` also writes a cProfile of
each warm child (``DIR/<engine>-<round>.prof``). One JSON line per run to ``--out`` and stdout:
engine, round, wall_s (the whole process, as the user waits), cpu_s (the process and its reaped
children), the child's timers, the members' result hash (bit-identity across engines), the
1-minute load average before and after, the machine.
"""

from __future__ import annotations

import argparse
import hashlib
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
ROOT = os.path.join(HERE, "..")

#: The child: the jaxleaf command line with timers (argv: result json path, then the CLI's args).
CHILD = r"""
import json, os, sys, time, resource
t0 = time.perf_counter()
prof = os.environ.get("SCREEN_WARM_PROFILE")
if prof:
    import cProfile
    pr = cProfile.Profile()
    pr.enable()
import jax
t_jax = time.perf_counter() - t0
from jax._src import monitoring
ev = {"trace": 0.0, "lower": 0.0, "backend": 0.0, "n_backend": 0}
def listen(event, duration, **kw):
    for k, s in (("trace", "jaxpr_trace_duration"), ("lower", "jaxpr_to_mlir_module_duration"),
                 ("backend", "backend_compile_duration")):
        if event.endswith(s):
            ev[k] += duration
            if k == "backend":
                ev["n_backend"] += 1
monitoring.register_event_duration_secs_listener(listen)
import importlib.util as u
m = __import__("jaxleaf.cli.main" if u.find_spec("jaxleaf.cli") else "jaxleaf._cli",
               fromlist=["main"])
import jaxleaf.screening.cli  # noqa
t_import = time.perf_counter() - t0
t1 = time.perf_counter()
rc = m.main(sys.argv[2:])
t_screen = time.perf_counter() - t1
if prof:
    pr.disable()
    pr.dump_stats(prof)
ru = resource.getrusage(resource.RUSAGE_SELF)
# the main thread's CPU time (Python: imports, host work, dispatch); the rest of the process's
# CPU time is XLA's threads (the device loops, compiles), load-independent unlike wall time
main_cpu = time.thread_time()
out = {"rc": rc, "main_thread_cpu_s": main_cpu, "import_jax_s": t_jax, "import_s": t_import,
       "screen_s": t_screen, "self_cpu_s": ru.ru_utime + ru.ru_stime}
out.update(ev)
try:
    from jaxleaf.mechanics import export_cache as ec
    out["export_stats"] = dict(ec.stats)
    out["batch_export_stats"] = dict(getattr(ec, "batch_stats", {}))
    out["export_times"] = dict(getattr(ec, "times", {}))
    from jaxleaf.mechanics import batch as _b
    out["batch_timers"] = dict(getattr(_b, "timers", {}))
except Exception:
    pass
with open(sys.argv[1], "w") as f:
    json.dump(out, f)
sys.exit(rc)
"""


def write_screen(path: str, members: int, cells: int) -> None:
    """The issue's Fig. 2A/B screen (as ``screen.vs_virtualleaf`` writes it), ``members`` of it."""
    cfg = os.path.join(os.path.abspath(ROOT), "configs", "fig2a_stiff_margin.toml")
    seeds = list(range(1, max(members // 4, 1) + 1))
    with open(path, "w") as f:
        f.write(f'[screen]\nscene = "{cfg}"\nseeds = {seeds}\n'
                f'[set]\n"run.max_cells" = {cells}\n'
                '[parameters]\n"mechanics.rel_perimeter_stiffness" = [0.5, 1.0, 1.5, 2.0]\n'
                '[metrics]\nbuiltin = ["cells", "convexity"]\n')


def results_hash(out_dir: str) -> str:
    """sha256 of the members' result rows without their wall times (bit-identity check)."""
    h = hashlib.sha256()
    d = os.path.join(out_dir, "members")
    for name in sorted(os.listdir(d)):
        with open(os.path.join(d, name)) as f:
            row = json.load(f)
        row.pop("wall_s", None)
        h.update(json.dumps(row, sort_keys=True).encode())
    return h.hexdigest()[:16]


def run_one(src, cache, screen_file, tmp, tag, scheduler, profile, env_extra):
    out = os.path.join(tmp, f"out-{tag}")
    shutil.rmtree(out, ignore_errors=True)
    res = os.path.join(tmp, f"res-{tag}.json")
    env = dict(os.environ, JAXLEAF_CACHE_DIR=cache, PYTHONPATH=os.path.abspath(src),
               JAX_ENABLE_X64="1")
    env.update(env_extra)
    cmd = [sys.executable, "-c", CHILD, res, "screen", screen_file, "--out", out, "--quiet",
           "--no-plot"]
    if scheduler != "none":
        cmd += ["--scheduler", scheduler]
        env.pop("XLA_FLAGS", None)
    else:  # one device and one core, as a local:N worker runs a batch
        env["XLA_FLAGS"] = "--xla_force_host_platform_device_count=1"
        if hasattr(os, "sched_getaffinity"):
            cmd = ["taskset", "-c", str(min(os.sched_getaffinity(0)))] + cmd
    if profile:
        env["SCREEN_WARM_PROFILE"] = profile
    load0 = os.getloadavg()[0]
    c0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    p = subprocess.run(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    wall = time.perf_counter() - t0
    c1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    if p.returncode != 0:
        raise SystemExit(f"{tag}: exit {p.returncode}: {p.stderr[-2000:]}")
    with open(res) as f:
        child = json.load(f)
    return dict(wall_s=round(wall, 3),
                cpu_s=round(c1.ru_utime + c1.ru_stime - c0.ru_utime - c0.ru_stime, 3),
                result_sha=results_hash(out), load_before=round(load0, 2),
                load_after=round(os.getloadavg()[0], 2),
                **{k: (round(v, 3) if isinstance(v, float) else v) for k, v in child.items()})


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--src", action="append", required=True,
                   help="engine source folder (repeat: engines run alternately)")
    p.add_argument("--label", action="append", help="a name per --src (default: its path)")
    p.add_argument("--env", action="append", default=[],
                   help="KEY=VALUE for the --src of the same position ('-': none)")
    p.add_argument("--members", type=int, default=8)
    p.add_argument("--cells", type=int, default=64)
    p.add_argument("--repeat", type=int, default=3)
    p.add_argument("--scheduler", default="none", help="none (one process, one device, one core)"
                   " or a jaxleaf screen --scheduler value such as local:2")
    p.add_argument("--profile", help="folder for a cProfile of every warm child")
    p.add_argument("--out", help="append the JSON lines to this file")
    p.add_argument("--note", default="", help="a note stored in every line")
    p.add_argument("--cache-root", help="keep the engines' cache folders here (cache<k>, by "
                   "--src position) instead of a temporary folder; with --no-cold a later run "
                   "reuses them")
    p.add_argument("--no-cold", action="store_true", help="skip the cold round (the caches in "
                   "--cache-root are filled already)")
    a = p.parse_args(argv)
    labels = a.label or a.src
    envs = [dict([e.split("=", 1)]) if e != "-" else {} for e in a.env] + [{}] * len(a.src)
    tmp = tempfile.mkdtemp(prefix="jaxleaf-screen-warm-")
    screen_file = os.path.join(tmp, "s.toml")
    write_screen(screen_file, a.members, a.cells)
    host = f"{platform.machine()} {os.cpu_count()} cores"
    started = time.strftime("%Y-%m-%dT%H:%M:%S")
    if a.profile:
        os.makedirs(a.profile, exist_ok=True)
    try:
        root = a.cache_root or tmp
        caches = [os.path.join(root, f"cache{k}") for k in range(len(a.src))]
        rounds = ([] if a.no_cold else ["cold"]) + [f"warm {i + 1}" for i in range(a.repeat)]
        for rnd in rounds:
            for k, src in enumerate(a.src):
                prof = (os.path.join(a.profile, f"{k}-{rnd.replace(' ', '')}.prof")
                        if a.profile and rnd != "cold" else None)
                r = run_one(src, caches[k], screen_file, tmp, f"{k}-{rnd}", a.scheduler, prof,
                            envs[k])
                row = dict(run=started, engine=labels[k], src=os.path.abspath(src), round=rnd,
                           members=a.members, cells=a.cells, scheduler=a.scheduler,
                           machine=host, note=a.note,
                           command="python benchmarks/screen_warm.py " + " ".join(
                               sys.argv[1:] if argv is None else argv), **r)
                line = json.dumps(row)
                print(line, flush=True)
                if a.out:
                    with open(a.out, "a") as f:
                        f.write(line + "\n")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
