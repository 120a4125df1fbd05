"""Screen throughput: simulations per hour against batch size, batched vs one after another.

    python benchmarks/screen.py [--quick] [--json] [--sizes 1,8,32,128] [--cells 128]
                                [--modes vmap,map] [--what growth,chemistry]
    python benchmarks/screen.py --what end-to-end|end-to-end-chem --sizes 32 [--cache DIR]
                                [--cli-members 4]
    python benchmarks/screen.py --what chem-designs --sizes 1,2,4,8,32,128
    python benchmarks/screen.py --what host-devices --sizes 32 --cells 128 [--t1 100]
    python benchmarks/screen.py --what vs-virtualleaf [--src SRC ...] [--members 32] [--json]

Two workloads:
- growth: the Fig. 2A scene (configs/fig2a_stiff_margin.toml) grown from one cell to ``--cells``
  cells, members differing in seed (and margin stiffness), as :class:`BatchSimulation`;
- chemistry: a chemistry-only screen on VirtualLeaf's 293-cell leaf (tutorial3_init.xml, read with
  ``jaxleaf.read_leafml``), the venation model over a log sample of ``transport`` and ``D``
  rates, ``--t1`` time units in one solve per member, as :func:`integrate_batch`.

- end-to-end (``--what end-to-end``): ``jaxleaf screen`` wall clock, compilation included, for
  the largest ``--sizes`` members: one after another, one batch, and a local Dask cluster of
  ``--workers`` processes (unpinned, and pinned one per core); plus the shell loop a user would
  write without ``jaxleaf screen``: ``--cli-members`` members as separate ``jaxleaf run
  --no-pictures`` processes, one after another (each starts Python, compiles and runs;
  throughput is a rate, so a few members give it). ``--cache DIR`` switches the persistent
  compilation cache on and runs each configuration twice (first run, rerun).
  ``--what end-to-end-chem``: the same for a chemistry-only screen of the Fig. 4 scene.
- host-devices: one process with one XLA CPU device per core against one device
  (:func:`host_devices`), growth and chemistry-only ``map`` batches. Run it on its own: it gives
  this whole process one device per core.
- vs-virtualleaf: the speed issue's 32-member Fig. 2A/B screen as ``jaxleaf screen`` processes,
  one process and ``--scheduler local:N``, first run and rerun, for one or more engines side by
  side (:func:`vs_virtualleaf`).
- chem-designs: per-member cost of the chemistry right-hand side and of whole solves for each
  way of batching them (:func:`chem_designs`), the measurement behind "batches do not share
  work on this CPU".

Baseline ("sequential"): the same members run one after another with the ordinary engine
(``Simulation.run`` / ``integrate``), warm (compiled once before timing). Batched numbers are
first runs: ``compile_s`` (time in tracing and XLA compilation, from JAX's monitoring events) is
reported apart from ``run_s = wall_s - compile_s``; throughput uses ``run_s``. Prints a table, or
one JSON object per line with ``--json``. Runs unchanged on a GPU (``--sizes`` up to 128+).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import platform
import subprocess
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "src"))

import _layout  # noqa: E402  (the command line of an engine before the layer subpackages)

# jaxleaf leaves float64 off at import now: JAX reads this when it is first imported (here and
# in the child processes), whichever jaxleaf --src points at
os.environ.setdefault("JAX_ENABLE_X64", "1")

ROOT = os.path.join(os.path.dirname(__file__), "..")
LEAF = None
for cand in (os.path.join(ROOT, "..", "shared", "virtualleaf-leaves", "tutorial3_init.xml"),
             os.path.join(ROOT, "shared", "virtualleaf-leaves", "tutorial3_init.xml")):
    if os.path.isfile(cand):
        LEAF = cand
if LEAF is None:  # the copy shipped with the Fig. 4 scene
    LEAF = os.path.join(ROOT, "configs", "leaves", "tutorial3_init.xml.gz")


class CompileClock:
    """Seconds spent tracing/compiling (JAX monitoring events) since ``reset``."""

    def __init__(self):
        from jax._src import monitoring

        self.t = 0.0

        def listen(event, duration, **kw):
            if event.endswith(("backend_compile_duration", "jaxpr_trace_duration",
                               "jaxpr_to_mlir_module_duration")):
                self.t += duration

        monitoring.register_event_duration_secs_listener(listen)

    def reset(self):
        self.t = 0.0


def machine() -> str:
    import jax

    d = jax.devices()[0]
    kind = getattr(d, "device_kind", d.platform)
    return f"{platform.machine()} {os.cpu_count()} cores, {len(jax.devices())}x {kind}"


def growth(sizes, cells, modes, clock, emit):
    import jaxleaf
    from jaxleaf.mechanics.batch import BatchSimulation

    cfg = os.path.join(ROOT, "configs", "fig2a_stiff_margin.toml")

    def scene(i):
        return jaxleaf.load_scene(cfg, **{"run.max_cells": cells, "run.seed": 1 + i,
                                          "mechanics.rel_perimeter_stiffness":
                                              (1.0, 1.5, 2.0, 2.5)[i % 4]})

    # sequential baseline: warm-up (compiles every capacity on the way), then timed members
    sc = scene(0)
    clock.reset()
    t0 = time.perf_counter()
    sc.simulation().run(sc.steps, max_cells=cells)
    seq_compile = clock.t
    n_seq = min(4, max(sizes))
    clock.reset()
    t0 = time.perf_counter()
    steps = 0
    for i in range(n_seq):
        s = scene(i)
        sim = s.simulation()
        steps += len(sim.run(s.steps, max_cells=cells))
    wall = time.perf_counter() - t0
    # members grow through other capacities than the warm-up member: their compiles are not run
    seq = (wall - clock.t) / n_seq
    emit({"workload": "growth", "cells": cells, "mode": "sequential", "batch": 1,
          "members": n_seq, "wall_s": wall, "compile_s": seq_compile + clock.t,
          "run_s": seq * n_seq, "sims_per_hour": 3600 / seq, "speedup": 1.0,
          "steps_per_member": steps / n_seq})
    for mode in modes:
        for B in sizes:
            scenes = [scene(i) for i in range(B)]
            clock.reset()
            t0 = time.perf_counter()
            b = BatchSimulation([s.simulation() for s in scenes], mode=mode)
            b.run([s.steps for s in scenes], [cells] * B)
            wall = time.perf_counter() - t0
            comp = clock.t
            run = max(wall - comp, 1e-9)
            ok = sum(st.status == "ok" for st in b.status)
            emit({"workload": "growth", "cells": cells, "mode": mode, "batch": B, "members": B,
                  "ok": ok, "wall_s": wall, "compile_s": comp, "run_s": run,
                  "sims_per_hour": 3600 * B / run, "speedup": seq * B / run,
                  "rebuilds": b.n_rebuilds, "capacity_C": b.capacity.C})


def leaf_members(n: int):
    """VirtualLeaf's 293-cell leaf with the venation model's initial conditions, packed as a
    chemistry-only screen packs it (no headroom), and ``n`` venation models with ``transport``
    and ``D[0]`` sampled log-uniformly (seed 0). Returns ``(tissue, state, models)``."""
    import numpy as np

    import jaxleaf
    from jaxleaf.models import Venation

    t = jaxleaf.read_leafml(LEAF)
    Venation().initial_conditions(t)
    state = jaxleaf.pack(t, headroom=1.0)
    rng = np.random.default_rng(0)
    tr = np.exp(rng.uniform(np.log(0.01), np.log(0.1), n))
    D = np.exp(rng.uniform(np.log(1e-3), np.log(1e-1), n))
    return t, state, [Venation.from_params({"transport": a, "D": [d, 0.0]})
                      for a, d in zip(tr, D)]


def chemistry(sizes, modes, t1, clock, emit):
    import jax
    import numpy as np

    from jaxleaf.chemistry.solver import integrate
    from jaxleaf.mechanics.batch import integrate_batch

    if LEAF is None:
        emit({"workload": "chemistry", "skipped": "tutorial3_init.xml not found"})
        return
    t, state, ms = leaf_members(max(sizes))
    clock.reset()
    jax.block_until_ready(integrate(ms[0], state, t1).chem)
    seq_compile = clock.t
    n_seq = min(8, max(sizes))
    t0 = time.perf_counter()
    for m in ms[:n_seq]:
        jax.block_until_ready(integrate(m, state, t1).chem)
    seq = (time.perf_counter() - t0) / n_seq
    emit({"workload": "chemistry", "cells": t.n_cells, "mode": "sequential", "batch": 1,
          "members": n_seq, "wall_s": seq * n_seq, "compile_s": seq_compile, "run_s": seq * n_seq,
          "sims_per_hour": 3600 / seq, "speedup": 1.0})
    for mode in modes:
        for B in sizes:
            clock.reset()
            t0 = time.perf_counter()
            sol = integrate_batch(ms[:B], state, t1, mode=mode)
            jax.block_until_ready(sol.chem)
            wall = time.perf_counter() - t0
            comp = clock.t
            t0 = time.perf_counter()  # second call: warm
            jax.block_until_ready(integrate_batch(ms[:B], state, t1, mode=mode).chem)
            warm = time.perf_counter() - t0
            emit({"workload": "chemistry", "cells": t.n_cells, "mode": mode, "batch": B,
                  "members": B, "ok": int(np.sum(np.asarray(sol.ok))), "wall_s": wall,
                  "compile_s": comp, "run_s": warm, "sims_per_hour": 3600 * B / warm,
                  "speedup": seq * B / warm})


def chem_designs(sizes, t1, emit):
    """Why chemistry batches do not share work on this CPU: the per-member cost of the venation
    right-hand side and of whole solves (``t1``, Tsit5, rtol 1e-6) on VirtualLeaf's 293-cell leaf
    (512 cell slots, 1024 walls), for each way of batching, warm (compiled beforehand, best of 5):

    - ``rhs single``: the right-hand side of one member, 200 evaluations in one ``fori_loop``;
    - ``rhs vmap``: ``jax.vmap`` of it over members (batch axis first);
    - ``rhs batch-inner``: the gathers and segment sums written by hand on ``(cells, B, n)``
      arrays (each gathered row holds all members: contiguous), the model's rate functions
      vmapped over the inner axis;
    - ``solve single``: ``integrate`` of one member from Python (includes the call's dispatch);
    - ``solve vmap`` / ``solve map``: :func:`integrate_batch` (what a screen runs);
    - ``solve shared-step``: one diffrax solve of the stacked members' ODE (one step size for
      all, error norm = the largest member's masked RMS): a rejected design, kept here because
      it is the way a batch could share the solver's per-step work; its results differ from the
      members' own solves within tolerance.
    """
    import diffrax
    import equinox as eqx
    import jax
    import jax.numpy as jnp
    import numpy as np

    from jaxleaf.chemistry.solver import (
        MaskedRMSNorm,
        VectorField,
        _masks,
        canonical_model,
        integrate,
        make_context,
    )
    from jaxleaf.mechanics.batch import integrate_batch, stack_trees

    t, state, ms = leaf_members(max(sizes))
    ms = [canonical_model(m) for m in ms]
    vf = VectorField("physical")
    K = 200

    def best(fn, *a):
        jax.block_until_ready(fn(*a))
        ts = []
        for _ in range(5):
            t0 = time.perf_counter()
            jax.block_until_ready(fn(*a))
            ts.append(time.perf_counter() - t0)
        return min(ts)

    def row(design, B, seconds, **kw):
        emit({"workload": "chem-designs", "mode": design, "batch": B, "cells": t.n_cells,
              "us_per_member": seconds / B * 1e6, **kw})

    def loop(model, y):
        ctx = make_context(model, state, None)
        return jax.lax.fori_loop(0, K, lambda i, y: jax.tree.map(
            lambda a, d: a + 1e-6 * d, y, vf(0.0, y, (model, ctx))), y)

    def rhs_inner(models, ctx, c, w):  # c (C, B, n), w (W, B, 2, nw)
        C, B, n = c.shape
        ext = jnp.concatenate([c, jnp.zeros((1, B, n), c.dtype)], axis=0)
        i1, i2 = ctx.wall_cells[:, 0], ctx.wall_cells[:, 1]
        c1, c2 = ext[i1], ext[i2]
        wall = ctx.wall
        L = wall.length[:, None, None]
        inner = dict(in_axes=(0, 1, 1, 1), out_axes=1)
        dc = jax.vmap(lambda m, c: m.cell_dynamics(c, ctx.cell), in_axes=(0, 1),
                      out_axes=1)(models, c)
        flux = jnp.where(wall.internal[:, None, None], jax.vmap(
            lambda m, a, b, w: m.transport(a, b, w, wall), **inner)(models, c1, c2, w) * L, 0.0)
        bflux = jnp.where(wall.margin[:, None, None], jax.vmap(
            lambda m, a, w: m.boundary_flux(a, w, wall), in_axes=(0, 1, 1), out_axes=1)(
            models, c1, w) * L, 0.0)
        rates = jax.vmap(lambda m, a, b, w: m.wall_dynamics(a, b, w, wall), **inner)(
            models, c1, c2, w)
        sm = ctx.side_mask[:, None, :, None]
        cyt = jnp.where(sm, rates.cytosol, 0.0)
        into1, into2 = bflux - flux + cyt[:, :, 0], flux + cyt[:, :, 1]
        amount = (jax.ops.segment_sum(into1, i1, num_segments=C)
                  + jax.ops.segment_sum(into2, i2, num_segments=C)) * ctx.inv_area[:, None, None]
        return jnp.where(ctx.cell.mask[:, None, None], dc + amount, 0.0), jnp.where(
            sm, rates.membrane, 0.0)

    def loop_inner(models, y):
        ctx = make_context(ms[0], state, None)
        return jax.lax.fori_loop(0, K, lambda i, y: jax.tree.map(
            lambda a, d: a + 1e-6 * d, y, rhs_inner(models, ctx, *y)), y)

    class MaxNorm(eqx.Module):
        inner: MaskedRMSNorm

        def __call__(self, err):
            return jnp.max(jax.vmap(self.inner)(err))

    @jax.jit
    def shared_step(mb, c, w):
        ctx = make_context(ms[0], state, None)

        def rhs(t, y, args):
            return jax.vmap(lambda m, c, w: vf(t, (c, w), (m, ctx)))(mb, *y)

        norm = MaxNorm(MaskedRMSNorm(_masks(ctx, (c[0], w[0]))))
        sol = diffrax.diffeqsolve(
            diffrax.ODETerm(rhs), diffrax.Tsit5(), 0.0, t1, None, (c, w),
            stepsize_controller=diffrax.PIDController(rtol=1e-6, atol=1e-8, norm=norm),
            max_steps=4096, throw=False)
        return sol.ys[0][0], sol.stats["num_accepted_steps"]

    y0 = (state.data.chem, state.data.wall_chem)
    row("rhs single", 1, best(jax.jit(loop), ms[0], y0) / K)
    one = integrate(ms[0], state, t1)
    row("solve single", 1, best(lambda m: integrate(m, state, t1).chem, ms[0]),
        solver_steps=int(one.num_steps))
    for B in sizes:
        mb = stack_trees(ms[:B])
        yb = jax.tree.map(lambda x: jnp.stack([x] * B), y0)
        row("rhs vmap", B, best(jax.jit(jax.vmap(loop)), mb, yb) / K)
        yi = jax.tree.map(lambda x: jnp.stack([x] * B, 1), y0)
        row("rhs batch-inner", B, best(jax.jit(loop_inner), mb, yi) / K)
        ref = None
        for mode in ("vmap", "map"):
            sol = integrate_batch(ms[:B], state, t1, mode=mode)
            ref = sol.chem if ref is None else ref
            row(f"solve {mode}", B, best(lambda: integrate_batch(ms[:B], state, t1,
                                                                 mode=mode).chem),
                solver_steps=int(np.max(np.asarray(sol.num_steps))))
        out, ns = shared_step(mb, yb[0], yb[1])
        rel = float(jnp.max(jnp.abs(out - ref)) / jnp.max(jnp.abs(ref)))
        row("solve shared-step", B, best(lambda: shared_step(mb, yb[0], yb[1])[0]),
            solver_steps=int(ns), max_rel_diff_vs_own_solves=rel)


def host_devices(sizes, cells, t1, emit):
    """One process, one XLA CPU device per core (``use_host_devices``, as ``jaxleaf screen``
    runs) against one device, side by side, warm (each timed on its second run, compilation
    apart): a ``map`` batch of Fig. 2A members grown to ``cells`` (``min(8, max(sizes))``
    members), and a ``map`` chemistry-only batch of ``max(sizes)`` venation members on
    VirtualLeaf's 293-cell leaf (``t1``)."""
    import jax

    import jaxleaf
    from jaxleaf.mechanics.batch import BatchSimulation, integrate_batch

    devs = jax.devices()
    cfg = os.path.join(ROOT, "configs", "fig2a_stiff_margin.toml")
    B = min(8, max(sizes))
    for name, use in (("one device", devs[:1]), (f"{len(devs)} host devices", devs)):
        times = []
        for _ in range(2):
            scenes = [jaxleaf.load_scene(cfg, **{"run.max_cells": cells, "run.seed": 1 + i,
                                                 "mechanics.rel_perimeter_stiffness":
                                                     (1.0, 1.5, 2.0, 2.5)[i % 4]})
                      for i in range(B)]
            t0 = time.perf_counter()
            b = BatchSimulation([sc.simulation() for sc in scenes], mode="map", devices=use)
            b.run([sc.steps for sc in scenes], [cells] * B)
            times.append(time.perf_counter() - t0)
        emit({"workload": "host devices (growth)", "mode": name, "batch": B, "cells": cells,
              "members": B, "wall_s": times[1], "first_run_s": times[0],
              "sims_per_hour": 3600 * B / times[1]})
    B = max(sizes)
    t, state, ms = leaf_members(B)
    for name, use in (("one device", devs[:1]), (f"{len(devs)} host devices", devs)):
        def solve():
            return jax.block_until_ready(
                integrate_batch(ms, state, t1, mode="map", devices=use).chem)

        t0 = time.perf_counter()
        solve()
        first = time.perf_counter() - t0
        t0 = time.perf_counter()
        solve()
        emit({"workload": "host devices (chemistry)", "mode": name, "batch": B,
              "cells": t.n_cells, "members": B, "wall_s": time.perf_counter() - t0,
              "first_run_s": first})


def end_to_end(B, cells, workers, emit, cli_members=0, cache=None, workload="growth"):
    """``jaxleaf screen`` as a user runs it, wall clock including compilation, with batch_size 1
    (one after another), batch_size B (one batched program) and batch_size B/workers on a Dask
    LocalCluster of ``workers`` processes (this machine's cores), unpinned and pinned one per
    core (the default of ``--scheduler local:N``).

    ``workload``: ``"growth"``, the Fig. 2A screen (4 margin stiffnesses x B/4 seeds, grown to
    ``cells``); ``"chemistry"``, a chemistry-only screen of the Fig. 4 scene
    (configs/fig4_venation.toml: VirtualLeaf's 293-cell leaf, shipped) over ``transport`` x
    ``D[0]`` (log-spaced, B members), ``run.steps`` 300 (t = 3e4, one solve per member).

    ``cache``: a persistent compilation cache directory, switched on here as ``jaxleaf screen``
    does (Dask workers get it too); every configuration then runs twice, "cold" (compiling into
    the empty cache) and "warm" (the rerun a user makes after changing the screen file), and the
    shell loop's ``jaxleaf run`` processes use the same cache (one untimed warm-up round)."""
    import shutil
    import tempfile

    import numpy as np

    from jaxleaf.screening.run import screen
    from jaxleaf.screening.spec import load_screen

    tmp = tempfile.mkdtemp(prefix="jaxleaf-bench-")
    if workload == "growth":
        cfg = os.path.join(os.path.abspath(ROOT), "configs", "fig2a_stiff_margin.toml")
        text = (f'[screen]\nscene = "{cfg}"\nseeds = {max(B // 4, 1)}\nmode = "map"\n'
                f'[set]\n"run.max_cells" = {cells}\n'
                '[parameters]\n"mechanics.rel_perimeter_stiffness" = [1.0, 1.5, 2.0, 2.5]\n'
                '[metrics]\nbuiltin = ["cells", "convexity"]\n')

        def cli_args(i):  # member i of the screen above, as `jaxleaf run` options
            k, seed = [1.0, 1.5, 2.0, 2.5][i % 4], i // 4
            return ["--seed", str(seed), "--set", f"run.max_cells={cells}",
                    "--set", f"mechanics.rel_perimeter_stiffness={k}"]
    else:
        cfg = os.path.join(os.path.abspath(ROOT), "configs", "fig4_venation.toml")
        nt = max(k for k in range(1, int(B ** 0.5) + 1) if B % k == 0)  # nt x nd = B
        nd = B // nt
        trs = [float(f"{v:.4g}") for v in np.geomspace(0.02, 0.32, nt)]
        ds = [float(f"{v:.4g}") for v in np.geomspace(1e-7, 1e-4, nd)]
        text = (f'[screen]\nscene = "{cfg}"\nseeds = [1]\nmode = "map"\n'
                '[set]\n"run.steps" = 300\n'
                f'[parameters]\n"model.transport" = {trs}\n'
                f'"model.D" = {[[d, 0.0, 0.0, 0.0] for d in ds]}\n'
                '[metrics]\nbuiltin = ["chem_max", "chem_spread"]\n')
        B = nt * nd

        def cli_args(i):
            tr, d = trs[i // nd], ds[i % nd]
            return ["--set", "run.steps=300", "--set", f"model.transport={tr}",
                    "--set", f"model.D=[{d}, 0.0, 0.0, 0.0]"]
    path = os.path.join(tmp, "s.toml")
    with open(path, "w") as f:
        f.write(text)
    base = {}
    try:
        per = -(-B // workers)
        configs = [("one after another", 1, None, False), ("one batch", B, None, False),
                   (f"{workers} Dask workers, unpinned", per, f"local:{workers}", False),
                   (f"{workers} Dask workers, pinned", per, f"local:{workers}", True)]
        if cache:
            os.environ["JAXLEAF_CACHE_DIR"] = cache
            from jaxleaf.cli.main import enable_compilation_cache

            enable_compilation_cache()
            configs = [c for c in configs if "unpinned" not in c[0]]  # measured cold already
        rounds = ("cold", "warm") if cache else ("no cache",)
        for label, bs, sched, pin in configs:
            for rnd in rounds:
                spec = load_screen(path, batch_size=bs)
                t0 = time.perf_counter()
                res = screen(spec, out=None, scheduler=sched, progress=False, pin=pin)
                wall = time.perf_counter() - t0
                ok = sum(r["status"] == "ok" for r in res.rows)
                base.setdefault(rnd, wall)  # "one after another" in the same cache state
                emit({"workload": f"screen end-to-end ({workload})",
                      "cells": cells if workload == "growth" else None,
                      "mode": label,
                      "cache": rnd, "batch": bs, "members": len(res.rows), "ok": ok,
                      "wall_s": wall, "sims_per_hour": 3600 * len(res.rows) / wall,
                      "speedup": base[rnd] / wall})
        exe = os.path.join(os.path.dirname(sys.executable), "jaxleaf")
        # `jaxleaf screen` itself, one batch: the CLI asks XLA for one CPU device per core and
        # shards the batch over them (this process keeps one device for the rows above).
        from jaxleaf.screening.devices import _usable_cores

        ncores = len(_usable_cores())
        for rnd in rounds:
            env = dict(os.environ, JAXLEAF_CACHE_DIR=cache or "")
            env.pop("XLA_FLAGS", None)
            t0 = time.perf_counter()
            subprocess.run([exe, "screen", path, "--out", os.path.join(tmp, f"clis{rnd}"),
                            "--quiet", "--no-plot", "--batch-size", str(B)], check=True,
                           stdout=subprocess.DEVNULL, env=env)
            wall = time.perf_counter() - t0
            emit({"workload": f"screen end-to-end ({workload})",
                  "cells": cells if workload == "growth" else None,
                  "mode": f"jaxleaf screen process, one batch over {ncores} host devices",
                  "cache": rnd, "batch": B, "members": B, "wall_s": wall,
                  "sims_per_hour": 3600 * B / wall, "speedup": base[rnd] / wall})
        if cli_members:

            def loop(tag):
                t0 = time.perf_counter()
                for i in range(cli_members):
                    subprocess.run([exe, "run", cfg, "--quiet", "--no-pictures", "--out",
                                    os.path.join(tmp, f"cli{tag}{i}")] + cli_args(i),
                                   check=True, stdout=subprocess.DEVNULL, env=env)
                return time.perf_counter() - t0

            env = dict(os.environ, JAXLEAF_CACHE_DIR=cache or "")  # "": no cache, as labelled

            if cache:
                loop("warmup")  # the processes' programs into the cache
            wall = loop("")
            emit({"workload": f"screen end-to-end ({workload})",
                  "cells": cells if workload == "growth" else None,
                  "mode": "separate jaxleaf run processes", "cache": rounds[-1], "batch": 1,
                  "members": cli_members, "ok": cli_members, "wall_s": wall,
                  "sims_per_hour": 3600 * cli_members / wall,
                  "speedup": base[rounds[-1]] / (wall * B / cli_members)})
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


#: VirtualLeaf2021 on this machine kind (the speed issue's figure: release build, classic
#: mechanics, drawing and file output off; two runs at a time), used when no build is given.
VIRTUALLEAF_SCREEN_S = 33.9


def _children_cpu_s() -> float:
    """User + system CPU seconds of this process's finished (waited-for) child processes and
    theirs."""
    import resource

    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def vs_virtualleaf(emit, srcs, members=32, cells=128, workers=2, virtualleaf=None,
                   schedulers=None, batch_size=None):
    """The speed issue's screen, end to end as a user runs it: Fig. 2A/B, margin stiffness
    0.5 / 1 / 1.5 / 2 x seeds 1-8 (32 members), one cell -> ``cells`` cells, as ``jaxleaf
    screen`` processes: one process (the CLI shards its batches over one host device per core)
    and ``--scheduler local:N``; each first with an empty compilation cache ("first run"), then
    again ("rerun"). ``srcs``: engine source folders to compare side by side (this checkout's
    and, e.g., a ``git worktree`` of an earlier commit), run alternately per configuration so
    they share the machine's load. ``virtualleaf``: a benchmark build of VirtualLeaf2021
    (benchmarks/virtualleaf.py), whose own screen (``workers`` runs at a time) is then measured
    before each jaxleaf configuration, so every ratio is side by side; without it the ratio uses
    the issue's figure (:data:`VIRTUALLEAF_SCREEN_S`)."""
    import shutil
    import tempfile

    tmp = tempfile.mkdtemp(prefix="jaxleaf-vsvl-")
    cfg = os.path.join(os.path.abspath(ROOT), "configs", "fig2a_stiff_margin.toml")
    seeds = list(range(1, members // 4 + 1))
    text = (f'[screen]\nscene = "{cfg}"\nseeds = {seeds}\n'
            f'[set]\n"run.max_cells" = {cells}\n'
            '[parameters]\n"mechanics.rel_perimeter_stiffness" = [0.5, 1.0, 1.5, 2.0]\n'
            '[metrics]\nbuiltin = ["cells", "convexity"]\n')
    path = os.path.join(tmp, "s.toml")
    with open(path, "w") as f:
        f.write(text)
    try:
        for sched in schedulers or (None, f"local:{workers}"):
            vl_s = VIRTUALLEAF_SCREEN_S
            if virtualleaf:
                import virtualleaf as vl

                rec = vl.screen(virtualleaf, members, cells, workers)
                vl_s = rec["wall_s"]
                emit(dict(rec, workload=f"vs-virtualleaf screen (Fig. 2A/B, {members} members)"))
            caches = {src: os.path.join(tmp, f"cache{k}-{sched}") for k, src in enumerate(srcs)}
            for rnd in ("first run", "rerun"):
                for k, src in enumerate(srcs):
                    env = dict(os.environ, JAXLEAF_CACHE_DIR=caches[src],
                               PYTHONPATH=os.path.abspath(src))
                    env.pop("XLA_FLAGS", None)
                    out = os.path.join(tmp, f"out{k}-{sched}-{rnd[0]}")
                    cmd = [sys.executable, "-c", _layout.CLI_MAIN, "screen", path, "--out", out,
                           "--quiet", "--no-plot"] + (["--scheduler", sched] if sched else [])
                    if batch_size:
                        cmd += ["--batch-size", str(batch_size)]
                    c0 = _children_cpu_s()
                    t0 = time.perf_counter()
                    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, env=env)
                    wall = time.perf_counter() - t0
                    with open(os.path.join(out, "results.csv"), "rb") as f:  # no wall times
                        rows_sha = hashlib.sha256(f.read()).hexdigest()[:16]
                    emit({"workload": "vs-virtualleaf screen (Fig. 2A/B, 32 members)",
                          "engine": os.path.abspath(src), "cells": cells, "members": members,
                          "mode": sched or "one process", "cache": rnd, "wall_s": wall,
                          # the screen process and its Dask workers (reaped before it exits)
                          "cpu_s": _children_cpu_s() - c0,
                          "load_avg": [round(x, 2) for x in os.getloadavg()],
                          "rows_sha256": rows_sha,
                          # None: the screen's default (32; on Dask split over the workers)
                          "batch_size": batch_size,
                          "virtualleaf_s": vl_s, "virtualleaf_measured": bool(virtualleaf),
                          "vs_virtualleaf": vl_s / wall})
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="small sizes (a minute or two)")
    p.add_argument("--json", action="store_true", help="one JSON object per line")
    p.add_argument("--sizes", help="batch sizes, e.g. 1,8,32,128")
    p.add_argument("--cells", type=int, help="grow Fig. 2A to this many cells (default 128)")
    p.add_argument("--modes", default="vmap,map", help="batch modes: vmap, map")
    p.add_argument("--what", default="growth,chemistry",
                   help="workloads: growth, chemistry, end-to-end (growth screen), "
                        "end-to-end-chem (chemistry-only screen), chem-designs, host-devices")
    p.add_argument("--t1", type=float, default=100.0, help="chemistry: time integrated")
    p.add_argument("--workers", type=int, default=os.cpu_count() or 2,
                   help="end-to-end: Dask worker processes")
    p.add_argument("--cache", help="end-to-end: persistent compilation cache directory (empty "
                   "or new); runs every configuration cold, then warm")
    p.add_argument("--cli-members", type=int, default=0,
                   help="end-to-end: also time this many members as separate `jaxleaf run` "
                        "processes (the shell-loop baseline)")
    p.add_argument("--src", action="append", default=None,
                   help="vs-virtualleaf: engine source folder (repeat to compare; default: this "
                        "checkout's src)")
    p.add_argument("--members", type=int, default=32, help="vs-virtualleaf: screen members")
    p.add_argument("--schedulers", help="vs-virtualleaf: e.g. 'one,local:2' (default both)")
    p.add_argument("--batch-size", type=int, help="vs-virtualleaf: jaxleaf screen --batch-size")
    p.add_argument("--virtualleaf", help="vs-virtualleaf: a VirtualLeaf2021 benchmark build "
                   "(benchmarks/virtualleaf.py build --prefix), timed side by side")
    a = p.parse_args(argv)
    sizes = [int(x) for x in (a.sizes or ("1,4" if a.quick else "1,8,32,128")).split(",")]
    cells = a.cells or (16 if a.quick else 128)
    modes = a.modes.split(",")
    whats = a.what.split(",")
    if "host-devices" in whats:
        from jaxleaf.screening.devices import use_host_devices

        use_host_devices()  # before anything starts JAX's backends (machine() below does)
    clock = CompileClock()
    host = machine()
    rows = []

    def emit(r):
        r["machine"] = host
        r["load_avg_1min"] = round(os.getloadavg()[0], 2)  # shared machine: say how loaded
        rows.append(r)
        if a.json:
            print(json.dumps(r), flush=True)
        else:
            keys = ("workload", "mode", "batch", "members", "cells", "compile_s", "run_s",
                    "sims_per_hour", "speedup", "us_per_member", "solver_steps", "wall_s",
                    "first_run_s")
            print("  ".join(f"{k}={r[k]:.4g}" if isinstance(r.get(k), float) else f"{k}={r.get(k)}"
                            for k in keys if k in r), flush=True)

    if "chemistry" in a.what.split(","):
        chemistry(sizes, modes, a.t1 if not a.quick else min(a.t1, 20.0), clock, emit)
    if "growth" in a.what.split(","):
        growth(sizes, cells, modes, clock, emit)
    if "host-devices" in whats:
        host_devices(sizes, cells, a.t1, emit)
    if "end-to-end" in whats:
        end_to_end(max(sizes), cells, a.workers, emit, a.cli_members, a.cache)
    if "chem-designs" in whats:
        chem_designs(sizes, a.t1, emit)
    if "vs-virtualleaf" in whats:
        vs_virtualleaf(emit, a.src or [os.path.join(ROOT, "src")], a.members, a.cells or 128,
                       a.workers, a.virtualleaf,
                       [None if x == "one" else x for x in a.schedulers.split(",")]
                       if a.schedulers else None, a.batch_size)
    if "end-to-end-chem" in whats:
        end_to_end(max(sizes), cells, a.workers, emit, a.cli_members, a.cache, "chemistry")
    return 0


if __name__ == "__main__":
    sys.exit(main())
