"""Time and memory of the fit gradient on a ~1000-cell tissue, RecursiveCheckpointAdjoint vs
DirectAdjoint (jaxleaf.fitting).

    .venv/bin/python benchmarks/fit_memory.py [--n 32] [--repeats 5] [--adjoints recursive direct]

The loss: mean squared error of the Fig. 3 morphogen (diffusion, decay, tip source) on a fixed
``n x n`` hex tissue (32 x 32 = 1024 cells) at 4 data times, gradient w.r.t. (log D, log decay).
Reported per adjoint: solver steps, compile time, gradient time (median of ``repeats`` after a
warm-up, ``block_until_ready``), the forward loss time, XLA's compiled memory analysis of the
gradient program (temporaries + arguments + outputs) and the process's peak RSS
(``resource.getrusage``; a process-wide high-water mark, so each adjoint runs in its own process).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import time

# jaxleaf leaves float64 off at import now: JAX reads this when it is first imported (here and
# in the child processes), whichever jaxleaf --src points at
os.environ.setdefault("JAX_ENABLE_X64", "1")


def one(adjoint: str, n: int, repeats: int) -> dict:
    import equinox as eqx
    import jax
    import jax.numpy as jnp
    import numpy as np

    import jaxleaf  # noqa: F401
    from jaxleaf import hex_tissue
    from jaxleaf.fitting.data import _device_targets
    from jaxleaf.fitting.params import _starts, get_values
    from jaxleaf.fitting.problem import setup
    from jaxleaf.fitting.synthetic import synthetic_columns
    from jaxleaf.models import Morphogen

    t = hex_tissue(n, n, radius=10.0)
    truth = Morphogen(D=(2.0,), aux_breakdown=0.05, leaf_tip_source=1.0)
    truth.initial_conditions(t)
    times = [10.0, 30.0, 80.0, 150.0]
    data = synthetic_columns(truth, t, times)
    start = Morphogen(D=(0.4,), aux_breakdown=0.25, leaf_tip_source=1.0)
    problem, tg = setup(start, t, data, ["D", "aux_breakdown"], adjoint=adjoint)
    dev = _device_targets(tg)
    u = jnp.asarray(_starts(problem.specs, get_values(problem.model, problem.specs)))

    def vg(uu, tt, pp):
        return jax.value_and_grad(pp.value)(uu, tt)

    def val(uu, tt, pp):
        return pp.value(uu, tt)

    dyn, static = eqx.partition((u, dev, problem), eqx.is_array)
    t0 = time.perf_counter()
    compiled = jax.jit(lambda d: vg(*eqx.combine(d, static))).lower(dyn).compile()
    compile_s = time.perf_counter() - t0
    mem = compiled.memory_analysis()
    vg_j = eqx.filter_jit(vg)
    val_j = eqx.filter_jit(val)
    jax.block_until_ready(vg_j(u, dev, problem))
    jax.block_until_ready(val_j(u, dev, problem))
    g_times, f_times = [], []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(vg_j(u, dev, problem))
        g_times.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        jax.block_until_ready(val_j(u, dev, problem))
        f_times.append(time.perf_counter() - t0)
    from jaxleaf.chemistry.solver import integrate

    sol = integrate(start, problem.source.state, times[-1], fields=problem.source.fields)
    out = {
        "adjoint": adjoint, "cells": t.n_cells, "capacity": int(tg.obs.shape[1]),
        "solver_steps": int(sol.num_steps), "compile_s": compile_s,
        "grad_s_median": float(np.median(g_times)), "loss_s_median": float(np.median(f_times)),
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
    }
    if mem is not None:
        out.update(temp_mb=mem.temp_size_in_bytes / 2**20,
                   args_mb=mem.argument_size_in_bytes / 2**20,
                   out_mb=mem.output_size_in_bytes / 2**20)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=32)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--adjoints", nargs="+", default=["recursive", "direct"])
    ap.add_argument("--child", help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.child:
        print(json.dumps(one(a.child, a.n, a.repeats)))
        return 0
    print(f"machine: {platform.machine()} {platform.processor() or ''} "
          f"{os.cpu_count()} CPUs, python {platform.python_version()}")
    rows = []
    for adj in a.adjoints:
        r = subprocess.run([sys.executable, __file__, "--child", adj, "--n", str(a.n),
                            "--repeats", str(a.repeats)], capture_output=True, text=True)
        if r.returncode:
            sys.stderr.write(r.stderr)
            return r.returncode
        rows.append(json.loads(r.stdout.strip().splitlines()[-1]))
    keys = ["adjoint", "cells", "solver_steps", "compile_s", "loss_s_median", "grad_s_median",
            "temp_mb", "args_mb", "peak_rss_mb"]
    print(" | ".join(keys))
    for r in rows:
        print(" | ".join(f"{r.get(k):.3g}" if isinstance(r.get(k), float) else str(r.get(k))
                         for k in keys))
    return 0


if __name__ == "__main__":
    sys.exit(main())
