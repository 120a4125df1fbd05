"""Where a new process's compile time goes: JAX's compile events per kind and the programs compiled,
growing Tutorial 1B to N cells with a persistent cache (warm after a first run).

    python benchmarks/compile_levels.py CELLS CACHE_DIR

Prints one JSON line: seconds and counts of tracing, lowering and backend compile (or cache load),
the programs compiled by name, wall seconds and the load average.
"""

import collections
import json
import logging
import os
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "src"))

# jaxleaf leaves float64 off at import now: JAX reads this when it is first imported (here and
# in the child processes), whichever jaxleaf --src points at
os.environ.setdefault("JAX_ENABLE_X64", "1")


def main():
    import jax

    jax.config.update("jax_compilation_cache_dir", sys.argv[2])
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    import jaxleaf as jl
    from jaxleaf.mechanics.simulate import MechanicsOptions, Simulation

    durs, cnt, names = collections.defaultdict(float), collections.Counter(), collections.Counter()

    def listener(event, duration, **kw):
        if "compile" in event or "trace" in event or "mlir" in event:
            durs[event] += duration
            cnt[event] += 1

    jax.monitoring.register_event_duration_secs_listener(listener)

    class Names(logging.Handler):
        def emit(self, r):
            m = r.getMessage()
            if m.startswith("Compiling"):
                names[m.split(" with ")[0][:80]] += 1

    jax.config.update("jax_log_compiles", True)
    logging.getLogger("jax").addHandler(Names())
    logging.getLogger("jax").setLevel(logging.DEBUG)
    t = jl.one_cell()
    params = jl.MechParams(lambda_length=100.0, T=1.0, mc_stepsize=0.4,
                           rel_perimeter_stiffness=2.0, energy_threshold=1000.0)
    sim = Simulation(t, params=params, mechanics=MechanicsOptions(), seed=1)
    t0 = time.perf_counter()
    while t.n_cells < int(sys.argv[1]):
        sim.advance(64)
    print(json.dumps({
        "cells": t.n_cells, "wall_s": round(time.perf_counter() - t0, 2), "packs": sim.n_packs,
        "load": round(os.getloadavg()[0], 2), "device": str(jax.devices()[0]),
        "events": {k: {"count": cnt[k], "s": round(v, 2)} for k, v in durs.items()},
        "compiled": dict(names)}))


if __name__ == "__main__":
    main()
