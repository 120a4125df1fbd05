"""Time one Metropolis sweep of a stored tissue: by capacity, admissibility test and dtype.

    python benchmarks/sweep.py SNAPSHOT.npz [--sweeps 200] [--repeat 5] [--json]

For the tissue in SNAPSHOT (e.g. written by ``benchmarks/grow.py --out DIR``) it packs the state
at the growth engine's capacity (``pow2``: headroom 1.5 rounded up to a power of two, what a
growing tissue gets) and at the needed sizes (``tight``, rounded up to a multiple of 8), and times
``--sweeps`` sweeps in one jitted ``fori_loop`` (Tutorial 1B parameters, T = 1), with the exact
admissibility test on and off (``check_simple``). Compilation is timed apart (first call) from
the run (median of ``--repeat`` further calls). One JSON line per configuration: capacity,
needed sizes, ms per sweep (wall
clock and process CPU time: on a shared machine the CPU time is the steadier), proposals per
second. Off is not a usable setting (cells may
self-intersect): it shows what the test costs.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time

_SRC = os.path.join(os.path.dirname(__file__), "..", "src")
if "--src" in sys.argv:  # another checkout's engine (side-by-side baselines)
    _SRC = sys.argv[sys.argv.index("--src") + 1]
sys.path.insert(0, _SRC)

import _layout  # noqa: E402

_layout.install()  # an engine from before the layer subpackages keeps its flat modules

# jaxleaf leaves float64 off at import now: JAX reads this when it is first imported (here and
# in the child processes), whichever jaxleaf --src points at
os.environ.setdefault("JAX_ENABLE_X64", "1")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("snapshot")
    ap.add_argument("--sweeps", type=int, default=200)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--dtype", default="float64", choices=["float64", "float32"])
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--policy", default="pow2,tight")
    ap.add_argument("--src", default=None, help="engine source folder (default: this checkout)")
    a = ap.parse_args(argv)

    import inspect

    import jax
    import jax.numpy as jnp

    import jaxleaf as jl
    from jaxleaf.io.snapshot import read_snapshot
    from jaxleaf.mechanics.energy import Hamiltonian
    from jaxleaf.mechanics.metropolis import sweep
    from jaxleaf.mechanics.simulate import MechanicsOptions
    from jaxleaf.tissue.packing import Capacity, needed_capacity, pack

    t = read_snapshot(a.snapshot)
    if isinstance(t, tuple):
        t = t[0]
    dtype = jnp.float64 if a.dtype == "float64" else jnp.float32
    need = needed_capacity(t)
    params = jl.MechParams(lambda_length=100.0, T=1.0, mc_stepsize=0.4,
                           rel_perimeter_stiffness=2.0, energy_threshold=1000.0)
    ham = Hamiltonian.from_names(MechanicsOptions().terms)
    tight = Capacity(*[max(8, -(-n // 8) * 8) if f != "G" else n
                       for f, n in zip(Capacity._fields, need)])
    configs = [(n, pack(t, None if n == "pow2" else tight, dtype)) for n in a.policy.split(",")]
    # engines before the screen have no cache argument
    screened = "cache" in inspect.signature(sweep).parameters
    variants = [(True, True), (True, False), (False, False)] if screened else [
        (True, False), (False, False)]
    for name, state in configs:
        for check, scr in variants:
            @jax.jit
            def run(state, key, check=check, scr=scr):
                def body(i, c):
                    pos, cache = c
                    out = sweep(state, ham, params, pos, jax.random.fold_in(key, i), "square",
                                check, *((cache,) if screened else ()))
                    return (out[0], out[1]) if screened else (out[0], None)
                cache = None
                if scr:
                    from jaxleaf.mechanics.metropolis import max_step, safe_cache

                    cache = safe_cache(state, state.data.pos,
                                   max_step(params.mc_stepsize, "square"))
                return jax.lax.fori_loop(0, a.sweeps, body, (state.data.pos, cache))[0]

            key = jax.random.PRNGKey(0)
            t0 = time.perf_counter()
            jax.block_until_ready(run(state, key))
            compile_s = time.perf_counter() - t0
            times, cpu = [], []
            for r in range(a.repeat):
                t0, c0 = time.perf_counter(), time.process_time()
                jax.block_until_ready(run(state, jax.random.PRNGKey(r + 1)))
                times.append(time.perf_counter() - t0)
                cpu.append(time.process_time() - c0)
            ms = 1e3 * statistics.median(times) / a.sweeps
            cpu_ms = 1e3 * statistics.median(cpu) / a.sweeps
            movable = int((~t.node_fixed).sum())
            out = {"capacity_policy": name, "check_simple": check, "screen": scr, "dtype": a.dtype,
                   "cells": t.n_cells, "nodes": t.n_nodes,
                   "capacity": state.capacity._asdict(), "needed": need._asdict(),
                   "first_call_s": round(compile_s, 3), "ms_per_sweep": round(ms, 3),
                   "cpu_ms_per_sweep": round(cpu_ms, 3),
                   "proposals_per_s": round(movable / (ms * 1e-3)),
                   "load": round(os.getloadavg()[0], 2), "device": str(jax.devices()[0])}
            print(json.dumps(out) if a.json else out, flush=True)


if __name__ == "__main__":
    main()
