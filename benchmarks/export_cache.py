"""Does serialising each capacity level's grow loop with ``jax.export`` cut a new process's compile
time? Plain jit against exported programs, each in fresh processes with a warm persistent cache.

    python benchmarks/export_cache.py [--cells 256] [--repeat 2] [--out results/export_cache.jsonl]
                                      [--cli]

A new ``jaxleaf run`` process traces and lowers every capacity level's
:func:`jaxleaf.mechanics.loop.grow_loop` before the persistent compilation cache can answer
(``compile_levels.py``). Modes, each growth in a new process:

- ``plain``: the engine's jitted ``_loop.grow_loop`` (forced, also on an engine that has the
  export path);
- ``export``: the prototype measured before the engine had it:
  ``jaxleaf.mechanics.simulate.grow_loop`` monkeypatched by a wrapper that flattens the traced
  arguments to a leaf list, looks up a serialised ``jax.export`` module keyed by everything that
  decides the program (source hash, JAX version, backend, x64 and PRNG flags, the static arguments'
  reprs, the argument tree structure and leaf avals), and calls ``jax.jit(exported.call)`` on the
  (committed) leaves; a missing module is exported (traced once) and written; the output pytree is
  rebuilt from a treedef computed on the host;
- ``engine``: the engine's own call site (``jaxleaf.mechanics.export_cache``), where it exists.

Export modes always call the exported module, so the process that writes the exports also writes
the XLA cache entries its readers hit. The engine is a frozen copy of this checkout's HEAD (``git
archive``: src and benchmarks/grow.py) unless ``--src`` names one. Order, one cache dir per mode,
the same growth as ``grow.py`` (Tutorial 1B, seed 1): each mode cold (the export modes write their
exports), then ``--repeat`` rounds of every mode warm. One JSON line per process: wall_s, cpu_s
(the process's CPU time over the growth; the machine is shared), process_wall_s (with Python and
JAX start-up), JAX's compile events (trace, lower, backend compile or cache load), the time spent
exporting/serialising and reading/deserialising (prototype), the final cell count and a hash of
the final positions (bit-identity of the modes), the load average and the machine.
``--cli`` times the whole ``jaxleaf run`` instead (:func:`cli_rounds`).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import platform
import subprocess
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
SRC = os.path.join(HERE, "..", "src")
if "--src" in sys.argv:  # a frozen copy of the engine (others may edit this checkout meanwhile)
    SRC = sys.argv[sys.argv.index("--src") + 1]
sys.path.insert(0, SRC)
# grow.py beside the frozen src if there is one (git archive HEAD src benchmarks/grow.py)
_GROW = os.path.join(SRC, "..", "benchmarks")
sys.path.insert(0, _GROW if os.path.exists(os.path.join(_GROW, "grow.py")) else HERE)

import _layout  # noqa: E402

_layout.install()  # an engine from before the layer subpackages keeps its flat modules


def machine() -> str:
    model = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    model = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return f"{os.cpu_count()}-core {platform.machine()} ({model})"


def install_export_path(export_dir: str, timing: dict):
    """Monkeypatch ``jaxleaf.mechanics.simulate.grow_loop`` with the exported-module wrapper."""
    import jax
    import jax.export

    import jaxleaf.mechanics.simulate as sim_mod
    from jaxleaf.mechanics.loop import LoopOut, Partial, grow_loop

    h = hashlib.sha256()
    for root, _, files in sorted(os.walk(os.path.join(SRC, "jaxleaf"))):
        for name in sorted(files):
            if name.endswith(".py"):
                p = os.path.join(root, name)
                h.update(os.path.relpath(p, SRC).encode())
                with open(p, "rb") as f:
                    h.update(f.read())
    base = [h.hexdigest(), jax.__version__, jax.default_backend(),
            str(jax.devices()[0].device_kind), str(jax.config.jax_enable_x64),
            str(jax.config.jax_default_prng_impl)]
    out_tree = jax.tree_util.tree_structure(
        LoopOut(*range(11), partial=Partial(*range(5))))
    mem: dict = {}
    dev = jax.devices()[0]

    def wrapper(state, ham, rule, params, key, *rest, **static):
        args = (state, rule, params, key) + tuple(rest)
        leaves, treedef = jax.tree_util.tree_flatten(args)
        avals = [jax.typeof(x) for x in leaves]
        parts = base + [repr(ham), repr(sorted(static.items())), str(treedef),
                        ";".join(a.str_short() + ("w" if a.weak_type else "") for a in avals)]
        k = hashlib.sha256("\n".join(parts).encode()).hexdigest()[:32]
        f = mem.get(k)
        if f is None:
            path = os.path.join(export_dir, k + ".jaxexp")
            exp = None
            if os.path.exists(path):
                t0 = time.perf_counter()
                with open(path, "rb") as fh:
                    exp = jax.export.deserialize(bytearray(fh.read()))
                timing["read_s"] += time.perf_counter() - t0
                timing["read"] += 1
            else:
                t0 = time.perf_counter()

                def flat(*lv):
                    a = jax.tree_util.tree_unflatten(treedef, lv)
                    out = grow_loop(a[0], ham, a[1], a[2], a[3], *a[4:], **static)
                    return jax.tree_util.tree_leaves(out)

                sds = [jax.ShapeDtypeStruct(a.shape, a.dtype, weak_type=a.weak_type)
                       for a in avals]
                exp = jax.export.export(jax.jit(flat))(*sds)
                blob = exp.serialize()
                tmp = path + f".{os.getpid()}.tmp"
                with open(tmp, "wb") as fh:
                    fh.write(blob)
                os.replace(tmp, path)
                timing["write_s"] += time.perf_counter() - t0
                timing["written"] += 1
            f = mem[k] = jax.jit(exp.call)
        # commit every leaf to the device: the exported call's outputs come back committed, and
        # a mix of committed and uncommitted inputs would be a new jit signature (a recompile)
        leaves = jax.device_put(leaves, dev)
        return jax.tree_util.tree_unflatten(out_tree, f(*leaves))

    sim_mod.grow_loop = wrapper


def child(a):
    import jax

    jax.config.update("jax_enable_x64", True)
    jax.config.update("jax_compilation_cache_dir", a.cache)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    import numpy as np
    from grow import _grow

    import jaxleaf as jl
    from jaxleaf.mechanics.simulate import MechanicsOptions, Simulation
    from jaxleaf.tissue.packing import needed_capacity

    ev = {"trace": 0.0, "lower": 0.0, "backend": 0.0, "n_backend": 0}
    names = {"/jax/core/compile/jaxpr_trace_duration": "trace",
             "/jax/core/compile/jaxpr_to_mlir_module_duration": "lower",
             "/jax/core/compile/backend_compile_duration": "backend"}
    compile_s = [0.0]

    def listener(event, duration, **kw):
        if event in names:
            ev[names[event]] += duration
            compile_s[0] += duration
            if names[event] == "backend":
                ev["n_backend"] += 1

    jax.monitoring.register_event_duration_secs_listener(listener)
    timing = {"write_s": 0.0, "written": 0, "read_s": 0.0, "read": 0}
    import jaxleaf.mechanics.loop
    import jaxleaf.mechanics.simulate

    if a.mode == "plain":
        jaxleaf.mechanics.simulate.grow_loop = jaxleaf.mechanics.loop.grow_loop
    elif a.mode == "export":
        install_export_path(a.exports, timing)
    g = argparse.Namespace(cells=a.cells, criterion="virtualleaf", seed=1, validate=False,
                           dtype="float64", capacity_steps=None)
    out, t = _grow(g, jl, MechanicsOptions, Simulation, needed_capacity, 1000.0, compile_s)
    rec = {k: out[k] for k in ("cells", "nodes", "steps", "sweeps", "wall_s", "compile_s",
                               "run_s", "cpu_s", "host_s", "device_s", "repacks")}
    rec.update({k: round(v, 3) if isinstance(v, float) else v for k, v in ev.items()})
    rec.update({k: round(v, 3) if isinstance(v, float) else v for k, v in timing.items()})
    ec = sys.modules.get("jaxleaf.mechanics.export_cache")
    if a.mode == "engine" and ec is not None:
        rec["engine_stats"] = dict(ec.stats)
    rec["pos_sha256"] = hashlib.sha256(np.ascontiguousarray(t.pos).tobytes()).hexdigest()[:16]
    print(json.dumps(rec), flush=True)


def cli_rounds(a, work, git, rounds):
    """``--cli``: the whole ``jaxleaf run configs/demo.toml --set run.max_cells=N`` (outputs and
    pictures included) as a new process, the engine of HEAD ("engine") against the same tree with
    ``_simulate`` importing the jitted loop ("plain"); each cold once, then warm, interleaved."""
    trees = {}
    for mode in ("plain", "engine"):
        root = os.path.join(work, "cli-" + mode)
        os.makedirs(root, exist_ok=True)
        arc = subprocess.run(["git", "-C", os.path.join(HERE, ".."), "archive", git, "src",
                              "configs/demo.toml"], capture_output=True, check=True).stdout
        subprocess.run(["tar", "-x", "-C", root], input=arc, check=True)
        if mode == "plain":
            f = os.path.join(root, "src", "jaxleaf", "mechanics", "simulate.py")
            if not os.path.exists(f):  # an engine before the layer subpackages
                f = os.path.join(root, "src", "jaxleaf", "_simulate.py")
            with open(f) as fh:
                text = fh.read()
            text = text.replace("from .export_cache import grow_loop", "from .loop import "
                                "grow_loop").replace("from ._export_cache import grow_loop",
                                                     "from ._loop import grow_loop")
            with open(f, "w") as fh:
                fh.write(text)
        trees[mode] = root
    order = [(m, "cold") for m in trees] + [(m, f"warm {i + 1}") for i in range(rounds)
                                            for m in trees]
    for mode, label in order:
        root = trees[mode]
        env = dict(os.environ, PYTHONPATH=os.path.join(root, "src"),
                   JAXLEAF_CACHE_DIR=os.path.join(root, "cache"))
        cmd = [sys.executable, "-c", _layout.CLI_MAIN, "run",
               os.path.join(root, "configs", "demo.toml"),
               "--set", f"run.max_cells={a.cells}", "--out", os.path.join(root, "out"),
               "--overwrite", "--quiet"]
        load0 = os.getloadavg()[0]
        t0 = time.perf_counter()
        p = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        _, status, ru = os.wait4(p.pid, 0)
        wall = time.perf_counter() - t0
        if status:
            raise SystemExit(f"cli {mode} {label} failed: {p.stderr.read().decode()[-2000:]}")
        n_exp = len(os.listdir(os.path.join(root, "cache", "jaxleaf-exports"))) if os.path.isdir(
            os.path.join(root, "cache", "jaxleaf-exports")) else 0
        yield {"mode": "cli " + mode, "cache": label, "process_wall_s": round(wall, 3),
               "cpu_s": round(ru.ru_utime + ru.ru_stime, 3), "exports_on_disk": n_exp,
               "cells": a.cells, "load_before": round(load0, 2),
               "load_after": round(os.getloadavg()[0], 2)}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cells", type=int, default=256)
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--out", default=os.path.join(HERE, "results", "export_cache.jsonl"))
    ap.add_argument("--workdir", default=None, help="cache dirs (default: a new temp dir)")
    ap.add_argument("--child", dest="mode", default=None, choices=["plain", "export", "engine"])
    ap.add_argument("--cache", default=None)
    ap.add_argument("--src", default=None,
                    help="engine source folder (default: this checkout's src; the source hash "
                         "of the export key changes whenever a file under it does)")
    ap.add_argument("--exports", default=None)
    ap.add_argument("--cli", action="store_true",
                    help="time the whole `jaxleaf run` instead (cli_rounds)")
    a = ap.parse_args(argv)
    if a.mode:
        return child(a)
    work = a.workdir or tempfile.mkdtemp(prefix="jaxleaf-export-bench-")
    git = subprocess.run(["git", "-C", HERE, "rev-parse", "--short", "HEAD"],
                         capture_output=True, text=True).stdout.strip()
    src = a.src
    if src is None:  # freeze the committed engine: others may edit this checkout meanwhile
        eng = os.path.join(work, "engine")
        os.makedirs(eng, exist_ok=True)
        arc = subprocess.run(["git", "-C", os.path.join(HERE, ".."), "archive", git, "src",
                              "benchmarks/grow.py"], capture_output=True, check=True).stdout
        subprocess.run(["tar", "-x", "-C", eng], input=arc, check=True)
        src = os.path.join(eng, "src")
    else:
        git += " (--src " + os.path.abspath(src) + ")"
    modes = ["plain", "export"] + (["engine"] if os.path.exists(
        os.path.join(src, "jaxleaf", "mechanics", "export_cache.py")) or os.path.exists(
        os.path.join(src, "jaxleaf", "_export_cache.py")) else [])
    dirs = {m: os.path.join(work, m) for m in modes}
    exports = os.path.join(work, "exports")
    for d in list(dirs.values()) + [exports]:
        os.makedirs(d, exist_ok=True)
    order = [(m, "cold" if m == "plain" else "cold (writes exports)") for m in modes]
    order += [(m, f"warm {i + 1}") for i in range(a.repeat) for m in modes]
    run_id = time.strftime("%Y-%m-%dT%H:%M:%S")
    if a.cli:
        with open(a.out, "a") as f:
            for rec in cli_rounds(a, work, git, a.repeat):
                rec = {"run": run_id, "commit": git, **rec, "machine": machine()}
                print(json.dumps(rec), flush=True)
                f.write(json.dumps(rec) + "\n")
        return
    with open(a.out, "a") as f:
        for mode, label in order:
            cmd = [sys.executable, __file__, "--child", mode, "--cells", str(a.cells),
                   "--cache", dirs[mode], "--exports", exports, "--src", src]
            load0 = os.getloadavg()[0]
            t0 = time.perf_counter()
            p = subprocess.run(cmd, capture_output=True, text=True)
            wall = time.perf_counter() - t0
            if p.returncode:
                sys.stderr.write(p.stderr)
                raise SystemExit(f"{mode} {label} failed")
            rec = json.loads(p.stdout.strip().splitlines()[-1])
            rec = {"run": run_id, "commit": git, "mode": mode, "cache": label,
                   "process_wall_s": round(wall, 3), **rec,
                   "load_before": round(load0, 2), "load_after": round(os.getloadavg()[0], 2),
                   "machine": machine()}
            print(json.dumps(rec), flush=True)
            f.write(json.dumps(rec) + "\n")
            f.flush()


if __name__ == "__main__":
    main()
