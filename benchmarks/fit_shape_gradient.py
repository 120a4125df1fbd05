"""Time and memory of one gradient through the polished equilibrium (jaxleaf.mechanics.equilibrium)
at 256 and 1024 cells.

    .venv/bin/python benchmarks/fit_shape_gradient.py [--cells 256 1024] [--repeats 3] [--json OUT]

Tissue: ``jaxleaf.random_tissue`` (a jittered hex patch, cell radius ~5, target areas 0.8-1.2x
the areas; no yielded nodes), packed without headroom, relaxed by 200 Metropolis sweeps at
T = 1 (area + wall springs, lambda_length 100, rel_perimeter_stiffness 2). The loss: squared
relative misfit of every cell's area and aspect ratio at the equilibrium polished from that
start, against the same observables at +1 % target areas. One gradient = polish (Newton-CG to
gtol 1e-9) + implicit adjoint (CG on Hessian-vector products), w.r.t. the 4 scalar mechanical
parameters and the per-cell target areas. Reported per size (each in its own process): the
Newton iterations, compile time of the gradient program (``jax.jit(...).lower().compile()``),
forward polish and gradient times (median of ``repeats`` after a warm-up,
``block_until_ready``), XLA's memory analysis of the gradient program and the peak RSS.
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


def one(cells: int, repeats: int) -> dict:
    import equinox as eqx
    import jax
    import jax.numpy as jnp
    import numpy as np

    import jaxleaf as jl
    from jaxleaf.mechanics import shape as _shape
    from jaxleaf.mechanics.equilibrium import EquilibriumSolver

    side = int(np.ceil(np.sqrt(cells)))
    t = jl.random_tissue(0, cells, radius=5.0 * side)
    ham = jl.Hamiltonian.from_names(["area", "wall_springs"])
    p = jl.MechParams(lambda_length=100.0, rel_perimeter_stiffness=2.0, T=1.0)
    s = jl.pack(t, headroom=1.0)
    s, _ = jl.relax(s, ham, p, jax.random.PRNGKey(0), 200, criterion="fixed")
    solver = EquilibriumSolver.for_state(s, ham, gtol=1e-9)
    names = ("area", "aspect_ratio")

    def obs(st, pp):
        return _shape.cell_observables(st, solver(st, pp).pos, names)

    target = obs(eqx.tree_at(lambda q: q.data.target_area, s, s.data.target_area * 1.01), p)
    live = s.graph.cell_mask[:, None]

    def loss(pp, ta):
        o = obs(eqx.tree_at(lambda q: q.data.target_area, s, ta), pp)
        r = jnp.where(live, (o - target) / jnp.where(live, target, 1.0), 0.0)
        return jnp.sum(r * r)

    vg = jax.value_and_grad(loss, argnums=(0, 1))
    t0 = time.perf_counter()
    compiled = jax.jit(vg).lower(p, s.data.target_area).compile()
    compile_s = time.perf_counter() - t0
    mem = compiled.memory_analysis()
    fwd = eqx.filter_jit(solver)
    eq = fwd(s, p)
    jax.block_until_ready(compiled(p, s.data.target_area))
    g_times, f_times = [], []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(compiled(p, s.data.target_area))
        g_times.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        jax.block_until_ready(fwd(s, p).pos)
        f_times.append(time.perf_counter() - t0)
    (val, (gp, gt)) = compiled(p, s.data.target_area)
    out = {"cells": t.n_cells, "nodes": t.n_nodes, "newton_iterations": int(eq.iterations),
           "converged": bool(eq.converged), "grad_norm": float(eq.grad_norm),
           "energy_start": float(eq.energy_start), "energy": float(eq.energy),
           "compile_s": compile_s, "forward_s_median": float(np.median(f_times)),
           "grad_s_median": float(np.median(g_times)),
           "grad_finite": bool(all(np.all(np.isfinite(np.asarray(x)))
                                   for x in jax.tree_util.tree_leaves((gp, gt)))),
           "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}
    if mem is not None:
        out.update(temp_mb=mem.temp_size_in_bytes / 2**20,
                   args_mb=mem.argument_size_in_bytes / 2**20)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cells", type=int, nargs="+", default=[256, 1024])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--json", help="append the rows (with the machine) to this JSON-lines file")
    ap.add_argument("--child", type=int, help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.child:
        print(json.dumps(one(a.child, a.repeats)))
        return 0
    machine = (f"{platform.machine()} {platform.processor() or ''} {os.cpu_count()} CPUs, "
               f"python {platform.python_version()}, load {os.getloadavg()[0]:.1f}")
    print(f"machine: {machine}")
    rows = []
    for n in a.cells:
        r = subprocess.run([sys.executable, __file__, "--child", str(n), "--repeats",
                            str(a.repeats)], capture_output=True, text=True)
        if r.returncode:
            sys.stderr.write(r.stderr)
            return r.returncode
        rows.append(json.loads(r.stdout.strip().splitlines()[-1]))
    keys = ["cells", "nodes", "newton_iterations", "compile_s", "forward_s_median",
            "grad_s_median", "temp_mb", "peak_rss_mb"]
    print(" | ".join(keys))
    for r in rows:
        print(" | ".join(f"{r.get(k):.3g}" if isinstance(r.get(k), float) else str(r.get(k))
                         for k in keys))
    if a.json:
        import datetime

        with open(a.json, "a") as f:
            for r in rows:
                f.write(json.dumps(dict(r, machine=machine, date=datetime.datetime.now(
                    datetime.UTC).isoformat(timespec="minutes"))) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
