"""Grow VirtualLeaf's Tutorial 1B from the one-cell start to N cells; report speed and statistics.

    python benchmarks/grow.py --cells 1024 --json [--criterion virtualleaf|per_node] [--out DIR]
                              [--repeat K] [--cache DIR] [--dtype float64|float32] [--seed S]

Tutorial 1B parameters: lambda_length 100, T 1, mc_stepsize 0.4, yielding_threshold 4,
rel_perimeter_stiffness 2, cell_expansion_rate 5 per step, division at 2x base area. Prints one JSON
line per repeat with cells, nodes, steps, sweeps, proposals, wall_s (including compilation),
compile_s (time spent tracing, lowering and compiling or loading from the cache, from JAX's
compilation events), run_s = wall_s - compile_s, proposals_per_s (over run_s), host_s (host-side
topology updates and packing), device_s (from dispatching each device program to its results on
the host, less compile_s: all compilation happens inside those calls), the needed and padded
table sizes of the final tissue
(``needed`` / ``capacity``), and the final tissue's statistics. ``--repeat K`` grows the tissue K
times in one process (the later repeats are warm: nothing left to compile). ``--out DIR`` writes
the final tissue as a snapshot. ``cpu_s`` is the process's CPU time over the run (steadier than
``wall_s`` when other work shares the machine); ``--capacity-steps K`` sets the capacity sizes per
octave. Runs on the engine in this checkout's ``src`` (or ``--src``).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

T_START = time.perf_counter()  # (the interpreter's own start-up comes before: see grow_startup.py)

_SRC = os.path.join(os.path.dirname(__file__), "..", "src")
if "--src" in sys.argv:  # another checkout's engine (side-by-side baselines)
    _SRC = sys.argv[sys.argv.index("--src") + 1]
sys.path.insert(0, _SRC)

import _layout  # noqa: E402

_layout.install()  # an engine from before the layer subpackages keeps its flat modules

# jaxleaf leaves float64 off at import now: JAX reads this when it is first imported (here and
# in the child processes), whichever jaxleaf --src points at
os.environ.setdefault("JAX_ENABLE_X64", "1")


def tissue_stats(t):
    """Mean neighbour number of interior cells, fraction of hexagons, convexity."""
    import numpy as np

    topo = t.topology
    nb = {}
    for c, d in zip(topo.he_cell.tolist(), topo.he_nb.tolist()):
        nb.setdefault(c, set()).add(d)
    interior = [c for c in range(t.n_cells) if -1 not in nb[c]]
    counts = np.array([len(nb[c]) for c in interior]) if interior else np.zeros(0)
    out = t.pos[topo.outline]
    area = float(t.areas().sum())
    try:
        from scipy.spatial import ConvexHull  # optional

        hull = ConvexHull(out).volume
    except Exception:  # monotone chain
        pts = sorted(map(tuple, out))

        def cross(o, a, b):
            return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])

        lo, hi = [], []
        for p in pts:
            while len(lo) >= 2 and cross(lo[-2], lo[-1], p) <= 0:
                lo.pop()
            lo.append(p)
        for p in reversed(pts):
            while len(hi) >= 2 and cross(hi[-2], hi[-1], p) <= 0:
                hi.pop()
            hi.append(p)
        h = np.array(lo[:-1] + hi[:-1])
        hull = 0.5 * abs(np.sum(h[:, 0] * np.roll(h[:, 1], -1) - np.roll(h[:, 0], -1) * h[:, 1]))
    return {
        "interior_cells": len(interior),
        "mean_neighbours_interior": float(counts.mean()) if counts.size else float("nan"),
        "fraction_hexagons": float((counts == 6).mean()) if counts.size else float("nan"),
        "convexity": area / hull if hull > 0 else float("nan"),
    }


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cells", type=int, default=256)
    ap.add_argument("--criterion", default="virtualleaf", choices=["virtualleaf", "per_node"])
    ap.add_argument("--energy-threshold", type=float, default=None,
                    help="default: 1000 (virtualleaf) or 0.5 per node (per_node)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--dtype", default="float64", choices=["float64", "float32"],
                    help="float dtype of the device state (mechanics)")
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--validate", action="store_true", help="validate() after every step")
    ap.add_argument("--out", default=None)
    ap.add_argument("--repeat", type=int, default=1)
    ap.add_argument("--src", default=None, help="engine source folder (default: this checkout)")
    ap.add_argument("--capacity-steps", type=int, default=None,
                    help="capacity sizes per octave (jaxleaf.tissue.packing.CAPACITY_STEPS)")
    ap.add_argument("--cache", default=None,
                    help="JAX persistent compilation cache dir (a second run then compiles "
                         "~nothing)")
    a = ap.parse_args(argv)

    import jax

    jax.config.update("jax_enable_x64", True)  # float64 state (older engines set it on import)
    if a.cache:
        jax.config.update("jax_compilation_cache_dir", a.cache)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)

    import jaxleaf as jl
    import jaxleaf.tissue.packing
    from jaxleaf.mechanics.simulate import MechanicsOptions, Simulation

    if a.capacity_steps is not None:
        jaxleaf.tissue.packing.CAPACITY_STEPS = a.capacity_steps
    from jaxleaf.tissue.packing import needed_capacity

    # (jax and jaxleaf together: _layout.install() above imports jaxleaf before jax is timed)
    imports = {"import_s": round(time.perf_counter() - T_START, 3)}
    compile_s = [0.0]

    # Measure compilation from JAX's own event durations (tracing + lowering + XLA compile).
    def listener(event, duration, **kw):
        if event in ("/jax/core/compile/jaxpr_trace_duration",
                     "/jax/core/compile/jaxpr_to_mlir_module_duration",
                     "/jax/core/compile/backend_compile_duration"):
            compile_s[0] += duration

    jax.monitoring.register_event_duration_secs_listener(listener)
    thr = a.energy_threshold
    if thr is None:
        thr = 1000.0 if a.criterion == "virtualleaf" else 0.5
    for _ in range(a.repeat):
        compile_s[0] = 0.0
        out, t = _grow(a, jl, MechanicsOptions, Simulation, needed_capacity, thr, compile_s)
        out.update(imports)
        ec = sys.modules.get("jaxleaf.mechanics.export_cache")
        if ec is not None and hasattr(ec, "times"):  # loading the exported programs (newer engines)
            out["export_times"] = {k: round(v, 3) for k, v in ec.times.items()}
        # the main thread's CPU (Python, host work); the device loops run on XLA's threads
        out["main_thread_cpu_s"] = round(time.thread_time(), 3)
        print(json.dumps(out) if a.json else out, flush=True)
    if a.out:
        os.makedirs(a.out, exist_ok=True)
        from jaxleaf.io.snapshot import write_snapshot

        write_snapshot(os.path.join(a.out, "final.npz"), t)


def _grow(a, jl, MechanicsOptions, Simulation, needed_capacity, thr, compile_s):
    import jax

    t = jl.one_cell()
    params = jl.MechParams(lambda_length=100.0, T=1.0, mc_stepsize=0.4,
                           rel_perimeter_stiffness=2.0, energy_threshold=thr)
    kw = {} if a.dtype == "float64" else {"dtype": getattr(jax.numpy, a.dtype)}
    sim = Simulation(t, params=params, mechanics=MechanicsOptions(criterion=a.criterion),
                     seed=a.seed, **kw)
    advance = getattr(sim, "advance", None)  # engines before the device loop step one by one
    t0, c0 = time.perf_counter(), time.process_time()
    sweeps = proposals = steps = caps = 0
    while t.n_cells < a.cells:
        recs = advance(64) if advance is not None and not a.validate else [sim.step()]
        for r in recs:
            steps += 1
            sweeps += r["sweeps"]
            proposals += r["proposals"]
            caps += r["hit_cap"]
        if a.validate:
            t.validate()
        if steps > 20000:
            break
    wall = time.perf_counter() - t0
    cpu = time.process_time() - c0
    out = {
        "cells": t.n_cells, "nodes": t.n_nodes, "steps": steps, "sweeps": sweeps,
        "proposals": proposals, "wall_s": round(wall, 3), "compile_s": round(compile_s[0], 3),
        "run_s": round(wall - compile_s[0], 3),
        # process CPU time (all threads): steadier than wall clock on a shared machine
        "cpu_s": round(cpu, 3), "load": round(os.getloadavg()[0], 2),
        "capacity_steps": getattr(sys.modules.get("jaxleaf.tissue.packing"), "CAPACITY_STEPS", 1),
        "proposals_per_s": round(proposals / max(wall - compile_s[0], 1e-9)),
        "host_s": round(getattr(sim, "host_s", float("nan")), 3),
        # (every compilation happens inside those device calls: take it out)
        "device_s": round(getattr(sim, "device_s", float("nan")) - compile_s[0], 3),
        "sweep_cap_hits": caps, "repacks": sim.n_packs, "criterion": a.criterion,
        "energy_threshold": thr, "dtype": a.dtype, "seed": a.seed,
        "capacity": sim.capacity._asdict(),
        "needed": needed_capacity(t)._asdict(),
        "backend": jax.default_backend(), "device": str(jax.devices()[0]),
        "engine": os.path.abspath(_SRC),
    }
    out.update(tissue_stats(t))
    return out, t


if __name__ == "__main__":
    main()
