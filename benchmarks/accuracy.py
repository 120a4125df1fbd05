"""What accuracy costs in time: chemistry work-precision, relaxation criteria, effect costs.

    python benchmarks/accuracy.py [--quick] [--only chemistry,mechanics,effects] [--out DIR]

Writes ``DIR`` (default ``benchmarks/accuracy/``): ``chemistry.csv``, ``mechanics.csv``,
``effects.csv``, ``results.json``, ``work_precision.png``, ``mechanics.png``, ``RESULTS.md`` (the
markdown tables, also printed). About 10-15 minutes on a 2-core CPU (``--quick``: ~3 minutes,
fewer tolerances and repeats, for checking the script).

Method (all times after a warm-up call, with ``jax.block_until_ready``, median of repeats; compile
time is excluded and reported apart where it matters):

1. Chemistry (``morphogen`` (Fig. 3), ``venation`` (VirtualLeaf's Tutorial 5), ``auxin_growth``
   (Fig. 5) and a stiff
   diffusion-decay case with rates from 1e-3 to ~1e4) on a fixed seeded random tissue
   (``random_tissue(seed=0, n=196)``: 196 cells) from seeded random initial chemicals, integrated
   over ``t = 0 .. 10``. Error: max over live entries of ``|y - ref| / (|ref| + 1e-8)`` against a
   float64 Dopri8 reference at ``rtol = 1e-13``, ``atol = 1e-15``. ``rtol`` swept 1e-2 .. 1e-10
   (``atol = 1e-3 * rtol``). The solve uses the engine's own vector field, masked RMS error norm
   and PID controller (``jaxleaf.chemistry.solver``), with the tolerances passed as traced values so
   a sweep compiles once per solver (the engine's ``Chemistry`` makes them static). Tsit5 against
   Dopri5 and float32 (Tsit5), all on the 196-cell tissue; Kvaerno5 (implicit, dense Jacobian,
   cost ~ n^2 per step) against Tsit5 on a small tissue (36 cells).
2. Mechanics: a Tutorial 1B tissue grown from one cell to 200 cells (cached in ``DIR``) gets one
   growth increment (``A_T += 5``) and is relaxed by each criterion / threshold / step size
   (3 seeds, medians). "Residual" is the energy after the relaxation minus the energy of a
   reference relaxation of 2000 fixed sweeps (same T = 1, so the reference carries thermal noise;
   a second reference seed gives the noise floor). Tissue statistics (mean cell area, area CV,
   mean aspect ratio) are compared with the reference's. Checkerboard against sequential sweeps
   (every node its own colour): time per proposal and energy after 100 fixed sweeps.
3. Effects: the time of one growth step (``Simulation.step``) with each effect alone on a static
   tissue (no growth/division/yielding, so every step does the same work): nothing, mechanics
   (area + wall springs, 20 fixed sweeps), mechanics + cell_length, chemistry only (auxin_growth,
   static tissue), mechanics + chemistry, all.

Timings on this machine are noisy (other processes share the two cores; +-20 % or more): read
ratios and orders of magnitude, not the last digit.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "src"))

import numpy as np  # noqa: E402

# jaxleaf leaves float64 off at import now: JAX reads this when it is first imported (here and
# in the child processes), whichever jaxleaf --src points at
os.environ.setdefault("JAX_ENABLE_X64", "1")

HERE = Path(__file__).resolve().parent


# ----------------------------------------------------------------------------- helpers
def _timeit(fn, repeats: int, warm: bool = True, long_s: float = 0.25):
    """Median wall time of ``fn()`` (which must block) over ``repeats`` calls, after one warm-up
    call (``warm=False``: the caller already ran it once). Calls that take longer than ``long_s``
    are timed once (their noise is relatively small, and the whole benchmark must stay short)."""
    out = fn() if warm else None
    ts = []
    for i in range(max(repeats, 1)):
        t0 = time.perf_counter()
        out = fn()
        ts.append(time.perf_counter() - t0)
        if ts[-1] > long_s:
            break
    return statistics.median(ts), out


def _write_csv(path: Path, rows: list) -> None:
    if not rows:
        return
    cols = list(dict.fromkeys(k for r in rows for k in r))
    tmp = path.with_name("." + path.name + ".tmp")
    with open(tmp, "w", newline="") as f:
        w = csv.DictWriter(f, cols)
        w.writeheader()
        w.writerows(rows)
    tmp.replace(path)


def _fmt(v, digits=3):
    if isinstance(v, float):
        if v != v:
            return "-"
        if v == 0:
            return "0"
        if abs(v) >= 1e4 or abs(v) < 1e-2:
            return f"{v:.{digits - 1}e}"
        return f"{v:.{digits}g}"
    return str(v)


def _table(rows: list, cols: list, headers: list | None = None) -> str:
    headers = headers or cols
    out = ["| " + " | ".join(headers) + " |", "|" + "|".join("---" for _ in cols) + "|"]
    for r in rows:
        out.append("| " + " | ".join(_fmt(r.get(c, "")) for c in cols) + " |")
    return "\n".join(out)


# ----------------------------------------------------------------------------- chemistry
def chemistry_bench(quick: bool, log) -> list:
    import diffrax
    import equinox as eqx
    import jax
    import jax.numpy as jnp

    import jaxleaf as jl
    from jaxleaf.chemistry.solver import SOLVERS, MaskedRMSNorm, VectorField, _masks, make_context
    from jaxleaf.models import AuxinGrowth, Morphogen, Venation

    T1 = 10.0
    MAX_STEPS = 1 << 16

    @eqx.filter_jit
    def solve(model, state, fields, y0, rtol, atol, solver_name: str):
        ctx = make_context(model, state, fields)
        ctrl = diffrax.PIDController(rtol=rtol, atol=atol, norm=MaskedRMSNorm(_masks(ctx, y0)))
        sol = diffrax.diffeqsolve(
            diffrax.ODETerm(VectorField("physical")), SOLVERS[solver_name](),
            jnp.zeros((), rtol.dtype), jnp.asarray(T1, rtol.dtype), None, y0, args=(model, ctx),
            saveat=diffrax.SaveAt(t1=True), stepsize_controller=ctrl, max_steps=MAX_STEPS,
            throw=False)
        return (sol.ys[0][0], sol.ys[1][0], sol.result == diffrax.RESULTS.successful,
                sol.stats["num_accepted_steps"], sol.stats["num_rejected_steps"])

    def setup(case, n):
        t = jl.random_tissue(seed=0, n=n)
        if case == "morphogen":
            model = Morphogen()
        elif case == "venation":
            model = Venation()
        elif case == "auxin_growth":
            # PIN made and broken down (VirtualLeaf's global defaults), as when RESULTS.md was
            # measured; AuxinGrowth's own defaults now follow its leaf file (no PIN production)
            model = AuxinGrowth(pin_prod=0.001, pin_prod_in_epidermis=0.1, pin_breakdown=0.001)
        else:  # stiff: fast diffusion (~1e4 per unit time over these walls) and slow decay 1e-3
            model = Morphogen(D=(2e3,), aux_breakdown=1e-3, leaf_tip_source=1.0)
        model.initial_conditions(t)
        rng = np.random.default_rng(1)
        t.chem = rng.uniform(0.0, 1.0, t.chem.shape)
        for k in list(t.wall_state):
            t.wall_state[k] = rng.uniform(0.0, 0.1, t.wall_state[k].shape)
        return t, model

    def cast(tree, dt):
        return jax.tree.map(lambda x: x.astype(dt) if isinstance(x, jax.Array)
                            and jnp.issubdtype(x.dtype, jnp.floating) else x, tree)

    rtols = [1e-2, 1e-4, 1e-6, 1e-8, 1e-10] if quick else [10.0 ** -k for k in range(2, 11)]
    reps = 1 if quick else 3
    rows = []
    cases = ["morphogen", "venation", "auxin_growth", "stiff"]
    runs = [("large", 196, "tsit5", "float64"), ("large", 196, "dopri5", "float64"),
            ("large", 196, "tsit5", "float32"), ("small", 36, "tsit5", "float64"),
            ("small", 36, "kvaerno5", "float64")]
    for case in cases:
        refs = {}
        for size, n in (("large", 196), ("small", 36)):
            t, model = setup(case, n)
            st = jl.pack(t)
            fields = {f: jnp.asarray(np.pad(t.cell[f],
                                               (0, st.graph.cell_mask.shape[0] - t.n_cells)))
                      for f in model.cell_fields}
            y0 = (st.data.chem, st.data.wall_chem)
            t0 = time.perf_counter()
            c, w, ok, ns, _ = solve(model, st, fields, y0, jnp.asarray(1e-13),
                                    jnp.asarray(1e-15), "dopri8")
            jax.block_until_ready(c)
            assert bool(ok), f"reference failed for {case}"
            refs[size] = (t, model, st, fields, y0, np.asarray(c), np.asarray(w))
            log(f"chemistry {case} {size}: reference dopri8 {int(ns)} steps "
                f"({time.perf_counter() - t0:.1f} s incl. compile)")
        for size, n, solver, dtn in runs:
            t, model, st, fields, y0, cref, wref = refs[size]
            dt = jnp.float32 if dtn == "float32" else jnp.float64
            m, s, f, y = (cast(model, dt), jl.pack(t, st.capacity, dt), cast(fields, dt),
                          cast(y0, dt))
            cm = np.asarray(st.graph.cell_mask)[:, None]
            sm = np.asarray(make_context(model, st, fields).side_mask)[..., None]
            compiled = False
            for rtol in rtols:
                if solver == "kvaerno5" and case in ("venation", "auxin_growth") and \
                        rtol not in (1e-4, 1e-6):
                    continue  # ~0.5 s per implicit step on the PIN systems: two points
                r, a = jnp.asarray(rtol, dt), jnp.asarray(rtol * 1e-3, dt)
                tc = time.perf_counter()
                if not compiled:
                    jax.block_until_ready(solve(m, s, f, y, r, a, solver))
                    compile_s = time.perf_counter() - tc
                    compiled = True
                sec, out = _timeit(lambda: jax.block_until_ready(solve(m, s, f, y, r, a, solver)),
                                   reps, warm=False)
                c, w, ok, ns, nr = out
                c, w = np.asarray(c, np.float64), np.asarray(w, np.float64)
                e1 = np.where(cm, np.abs(c - cref) / (np.abs(cref) + 1e-8), 0.0)
                e2 = np.where(sm, np.abs(w - wref) / (np.abs(wref) + 1e-8), 0.0)
                err = float(max(e1.max(initial=0), e2.max(initial=0)))
                row = dict(case=case, cells=t.n_cells, solver=solver, dtype=dtn, rtol=rtol,
                           atol=rtol * 1e-3, ok=bool(ok), error=err if bool(ok) else float("nan"),
                           steps=int(ns), rejected=int(nr), time_s=sec,
                           us_per_step=sec / max(int(ns) + int(nr), 1) * 1e6,
                           compile_s=compile_s)
                rows.append(row)
                log(f"  {case:12s} {size:5s} {solver:8s} {dtn} rtol {rtol:.0e}: "
                    f"{'ok ' if ok else 'FAIL'} err {err:.2e} steps {int(ns):6d} "
                    f"{sec * 1e3:8.2f} ms")
    return rows


def plot_chemistry(rows, out: Path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cases = list(dict.fromkeys(r["case"] for r in rows))
    fig, axes = plt.subplots(2, len(cases), figsize=(4.2 * len(cases), 7.5), squeeze=False)
    for j, case in enumerate(cases):
        rs = [r for r in rows if r["case"] == case]
        for key in dict.fromkeys((r["solver"], r["dtype"], r["cells"]) for r in rs):
            sel = [r for r in rs if (r["solver"], r["dtype"], r["cells"]) == key and r["ok"]]
            if not sel:
                continue
            lab = f"{key[0]} {key[1]} ({key[2]} cells)"
            axes[0, j].loglog([max(r["error"], 1e-17) for r in sel], [r["time_s"] for r in sel],
                              "o-", label=lab, ms=3)
            axes[1, j].loglog([r["rtol"] for r in sel], [r["steps"] for r in sel], "o-",
                              label=lab, ms=3)
        axes[0, j].set_title(case)
        axes[0, j].set_xlabel("max relative error vs dopri8 @ 1e-13")
        axes[0, j].set_ylabel("solve time [s] (median)")
        axes[1, j].set_xlabel("rtol")
        axes[1, j].set_ylabel("accepted steps")
        axes[1, j].invert_xaxis()
        axes[0, j].grid(True, which="both", alpha=0.3)
        axes[1, j].grid(True, which="both", alpha=0.3)
    axes[0, 0].legend(fontsize=7)
    fig.suptitle("Chemistry work-precision, t = 0..10 (2-core CPU, noisy timings)")
    fig.tight_layout()
    tmp = out.with_name("." + out.name + ".tmp.png")
    fig.savefig(tmp, dpi=90)
    plt.close(fig)
    tmp.replace(out)


# ----------------------------------------------------------------------------- mechanics
def grown_tissue(out: Path, log, cells: int = 200):
    import jaxleaf as jl
    from jaxleaf.mechanics.simulate import Simulation

    p = out / f"grown_{cells}.npz"
    if p.exists():
        try:
            return jl.read_snapshot(p)
        except ValueError:
            pass
    t0 = time.perf_counter()
    t = jl.one_cell()
    sim = Simulation(t, seed=1)
    while t.n_cells < cells:
        sim.step()
    jl.write_snapshot(p, t)
    log(f"grew a Tutorial 1B tissue to {t.n_cells} cells in {time.perf_counter() - t0:.1f} s")
    return t


def _stats(t):
    from jaxleaf.io.stats import aspect_ratios

    a = t.areas()
    return dict(mean_area=float(a.mean()), area_cv=float(a.std() / a.mean()),
                mean_aspect=float(np.mean(aspect_ratios(t))))


def mechanics_bench(quick: bool, out: Path, log) -> list:
    import jax

    import jaxleaf as jl
    from jaxleaf.mechanics.energy import Hamiltonian, MechParams
    from jaxleaf.mechanics.metropolis import relax
    from jaxleaf.mechanics.simulate import _energy

    base = grown_tissue(out, log)
    start = base.copy()
    start.cell["target_area"] = start.cell["target_area"] + 5.0  # one growth increment
    ham = Hamiltonian.from_names(("area", "wall_springs"))
    seeds = [0, 1]
    ref_sweeps = 600 if quick else 1500

    def run(criterion, thr, step, max_sweeps, seed, tissue=start, reps=1):
        st = jl.pack(tissue)
        params = MechParams(energy_threshold=thr, mc_stepsize=step)
        key = jax.random.PRNGKey(seed)

        def go():
            s2, stt = relax(st, ham, params, key, max_sweeps, criterion)
            return jax.block_until_ready(s2), stt

        sec, (s2, stt) = _timeit(go, reps)
        e = float(_energy(ham, s2, params))
        t2 = tissue.copy()
        jl.unpack_into(s2.data, t2)
        return sec, e, stt, t2

    e0 = float(_energy(ham, jl.pack(start), MechParams()))
    refs = []
    for seed in (100, 101):
        sec, e, stt, t2 = run("fixed", 0.0, 0.4, ref_sweeps, seed)
        refs.append((e, _stats(t2), sec))
        log(f"mechanics reference seed {seed}: {ref_sweeps} sweeps, E = {e:.1f} ({sec:.2f} s)")
    e_ref, s_ref = refs[0][0], refs[0][1]

    def dist(s):
        return dict(d_mean_area=abs(s["mean_area"] / s_ref["mean_area"] - 1),
                    d_area_cv=abs(s["area_cv"] - s_ref["area_cv"]),
                    d_mean_aspect=abs(s["mean_aspect"] / s_ref["mean_aspect"] - 1))

    rows = [dict(setting="start (unrelaxed)", criterion="-", threshold=float("nan"),
                 mc_stepsize=float("nan"), sweeps=0, time_s=0.0, residual_energy=e0 - e_ref,
                 accept_rate=float("nan"), **dist(_stats(start))),
            dict(setting="noise floor (2nd reference seed)", criterion="fixed",
                 threshold=float("nan"), mc_stepsize=0.4, sweeps=ref_sweeps, time_s=refs[1][2],
                 residual_energy=refs[1][0] - e_ref, accept_rate=float("nan"),
                 **dist(refs[1][1]))]
    settings = [("virtualleaf", 1000.0, 0.4), ("virtualleaf", 100.0, 0.4),
                ("virtualleaf", 10.0, 0.4), ("per_node", 2.0, 0.4), ("per_node", 0.5, 0.4),
                ("per_node", 0.1, 0.4), ("virtualleaf", 1000.0, 0.2),
                ("virtualleaf", 1000.0, 0.8), ("per_node", 0.5, 0.2), ("per_node", 0.5, 0.8),
                ("virtualleaf", 10.0, 0.8), ("per_node", 0.1, 0.8)]
    for crit, thr, step in settings:
        res = [run(crit, thr, step, 1000, s, reps=1) for s in seeds]
        med = lambda xs: float(statistics.median(xs))  # noqa: E731
        ds = [dist(_stats(r[3])) for r in res]
        row = dict(setting=f"{crit} {thr:g}, step {step:g}", criterion=crit, threshold=thr,
                   mc_stepsize=step, sweeps=med([int(r[2].sweeps) for r in res]),
                   time_s=med([r[0] for r in res]),
                   residual_energy=med([r[1] - e_ref for r in res]),
                   accept_rate=med([int(r[2].accepted) / max(int(r[2].proposals), 1)
                                    for r in res]),
                   **{k: med([d[k] for d in ds]) for k in ds[0]})
        rows.append(row)
        log(f"  {row['setting']:32s} sweeps {row['sweeps']:6.0f} {row['time_s'] * 1e3:8.1f} ms "
            f"residual {row['residual_energy']:10.1f} d_area {row['d_mean_area']:.1e} "
            f"d_cv {row['d_area_cv']:.1e} d_ar {row['d_mean_aspect']:.1e}")
    return rows, dict(e_ref=e_ref, e_start=e0, ref_sweeps=ref_sweeps, cells=start.n_cells,
                      nodes=start.n_nodes)


def growth_lag_bench(quick: bool, out: Path, log) -> list:
    """Ten growth increments (A_T += 5 each, topology fixed), each followed by one relaxation
    of the setting under test: how far the tissue lags behind a tightly relaxed run with the same
    target-area history (the lag accumulates, unlike in a single relaxation)."""
    import equinox as eqx
    import jax

    import jaxleaf as jl
    from jaxleaf.mechanics.energy import Hamiltonian, MechParams
    from jaxleaf.mechanics.metropolis import relax
    from jaxleaf.mechanics.simulate import _energy

    base = grown_tissue(out, log)
    ham = Hamiltonian.from_names(("area", "wall_springs"))
    n_steps = 5 if quick else 10
    st0 = jl.pack(base)

    def grow_run(criterion, thr, step, max_sweeps, seed, final_sweeps=0):
        params = MechParams(energy_threshold=thr, mc_stepsize=step)
        st = st0
        key = jax.random.PRNGKey(seed)
        sweeps, t_run = 0, 0.0
        for k in range(n_steps):
            st = eqx.tree_at(lambda s: s.data.target_area, st, st.data.target_area + 5.0)
            t0 = time.perf_counter()
            st, stt = relax(st, ham, params, jax.random.fold_in(key, k), max_sweeps, criterion)
            jax.block_until_ready(st.data.pos)
            t_run += time.perf_counter() - t0
            sweeps += int(stt.sweeps)
        if final_sweeps:
            st, _ = relax(st, ham, params, jax.random.fold_in(key, n_steps), final_sweeps,
                          "fixed")
        t = base.copy()
        jl.unpack_into(st.data, t)
        return t_run, sweeps, float(_energy(ham, st, params)), _stats(t)

    # warm-up (compile) once
    relax(st0, ham, MechParams(), jax.random.PRNGKey(0), 1, "virtualleaf")
    ref_per, ref_final = (100, 300) if quick else (200, 600)
    refs = [grow_run("fixed", 0.0, 0.4, ref_per, seed, ref_final) for seed in (100, 101)]
    log(f"growth lag reference: {n_steps} x {ref_per} sweeps + {ref_final}, "
        f"E = {refs[0][2]:.1f} / {refs[1][2]:.1f}")
    s_ref, e_ref = refs[0][3], refs[0][2]

    def dist(s):
        return dict(d_mean_area=abs(s["mean_area"] / s_ref["mean_area"] - 1),
                    d_area_cv=abs(s["area_cv"] - s_ref["area_cv"]),
                    d_mean_aspect=abs(s["mean_aspect"] / s_ref["mean_aspect"] - 1))

    rows = [dict(setting="noise floor (2nd reference seed)", criterion="fixed",
                 threshold=float("nan"), mc_stepsize=0.4, sweeps_per_step=ref_per,
                 time_per_step_s=refs[1][0] / n_steps, residual_energy=refs[1][2] - e_ref,
                 **dist(refs[1][3]))]
    settings = [("virtualleaf", 1000.0, 0.4), ("virtualleaf", 100.0, 0.4),
                ("virtualleaf", 10.0, 0.4), ("per_node", 2.0, 0.4), ("per_node", 0.5, 0.4),
                ("per_node", 0.1, 0.4), ("virtualleaf", 1000.0, 0.8),
                ("virtualleaf", 100.0, 0.8), ("per_node", 0.5, 0.8), ("per_node", 0.5, 0.2),
                ("per_node", 0.02, 0.4), ("per_node", 0.01, 0.4)]
    for crit, thr, step in settings:
        t_run, sweeps, e, s = grow_run(crit, thr, step, 1000, 0)
        row = dict(setting=f"{crit} {thr:g}, step {step:g}", criterion=crit, threshold=thr,
                   mc_stepsize=step, sweeps_per_step=sweeps / n_steps,
                   time_per_step_s=t_run / n_steps, residual_energy=e - e_ref, **dist(s))
        rows.append(row)
        log(f"  lag {row['setting']:32s} {row['sweeps_per_step']:6.1f} sweeps/step "
            f"{row['time_per_step_s'] * 1e3:7.1f} ms/step d_area {row['d_mean_area']:.1e} "
            f"d_cv {row['d_area_cv']:.1e} d_ar {row['d_mean_aspect']:.1e}")
    return rows, dict(n_steps=n_steps, ref_per=ref_per, ref_final=ref_final)


def checkerboard_bench(quick: bool, out: Path, log) -> list:
    import jax

    import jaxleaf as jl
    from jaxleaf.mechanics.energy import Hamiltonian, MechParams
    from jaxleaf.mechanics.metropolis import relax
    from jaxleaf.mechanics.simulate import _energy

    base = grown_tissue(out, log)
    start = base.copy()
    start.cell["target_area"] = start.cell["target_area"] + 5.0
    ham = Hamiltonian.from_names(("area", "wall_springs"))
    params = MechParams()
    rows = []
    sweeps_t, sweeps_e = (10, 50) if quick else (20, 100)
    for mode in ("checkerboard", "sequential"):
        t = start.copy()
        if mode == "sequential":
            t.colour = np.arange(t.n_nodes, dtype=np.int32)
        st = jl.pack(t)
        G = int(st.graph.n_colours)
        key = jax.random.PRNGKey(0)
        tc = time.perf_counter()
        jax.block_until_ready(relax(st, ham, params, key, sweeps_t, "fixed"))
        comp = time.perf_counter() - tc
        sec, (s2, stt) = _timeit(
            lambda: jax.block_until_ready(relax(st, ham, params, key, sweeps_t, "fixed")),
            1 if quick else 3)
        es = []
        for seed in (0, 1, 2):
            s3, _ = relax(st, ham, params, jax.random.PRNGKey(seed), sweeps_e, "fixed")
            es.append(float(_energy(ham, s3, params)))
        rows.append(dict(mode=mode, colours=G, nodes=t.n_nodes, sweeps=sweeps_t,
                         proposals=int(stt.proposals), time_s=sec,
                         ns_per_proposal=sec / int(stt.proposals) * 1e9,
                         first_call_s=comp, energy_after=statistics.median(es),
                         energy_spread=max(es) - min(es), energy_sweeps=sweeps_e))
        log(f"  {mode:12s} {G:5d} colours {sec / sweeps_t * 1e3:8.2f} ms/sweep "
            f"{rows[-1]['ns_per_proposal']:8.0f} ns/proposal, E after {sweeps_e} sweeps "
            f"{rows[-1]['energy_after']:.1f}")
    return rows


def plot_mechanics(rows, meta, out: Path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    floor = next(r for r in rows if r["setting"].startswith("noise"))
    for r in rows:
        if r["criterion"] in ("-", "fixed"):
            continue
        mk = "o" if r["criterion"] == "virtualleaf" else "s"
        col = {0.2: "tab:blue", 0.4: "tab:green", 0.8: "tab:red"}[r["mc_stepsize"]]
        for ax, y in ((axes[0], max(r["residual_energy"], 1e-1)),
                      (axes[1], max(r["d_mean_aspect"], 1e-6))):
            ax.loglog(max(r["time_s"], 1e-4), y, mk, color=col)
            ax.annotate(f"{r['criterion'][:2]} {r['threshold']:g}", (max(r["time_s"], 1e-4), y),
                        fontsize=6)
    axes[0].axhline(max(floor["residual_energy"], 1e-1), ls="--", c="gray", label="noise floor")
    axes[1].axhline(max(floor["d_mean_aspect"], 1e-6), ls="--", c="gray", label="noise floor")
    axes[0].set_ylabel("residual energy (E - E_ref)")
    axes[1].set_ylabel("|mean aspect ratio / ref - 1|")
    for ax in axes:
        ax.set_xlabel("relaxation time [s] (median)")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=7, title="o virtualleaf, s per_node; blue/green/red step 0.2/0.4/0.8",
                  title_fontsize=7)
    fig.suptitle(f"Relaxation after one growth increment, {meta['cells']} cells "
                 f"({meta['nodes']} nodes)")
    fig.tight_layout()
    tmp = out.with_name("." + out.name + ".tmp.png")
    fig.savefig(tmp, dpi=90)
    plt.close(fig)
    tmp.replace(out)


# ----------------------------------------------------------------------------- effects
def effects_bench(quick: bool, out: Path, log) -> list:
    from jaxleaf.chemistry.solver import Chemistry
    from jaxleaf.mechanics.simulate import MechanicsOptions, Simulation
    from jaxleaf.models import AuxinGrowth

    base = grown_tissue(out, log)
    steps = 4 if quick else 12
    configs = [
        ("nothing (host overhead)", None, False),
        ("mechanics (area + springs)", ("area", "wall_springs"), False),
        ("mechanics + cell_length", ("area", "wall_springs", "cell_length"), False),
        ("chemistry only (static tissue)", None, True),
        ("mechanics + chemistry", ("area", "wall_springs"), True),
        ("mechanics + cell_length + chemistry", ("area", "wall_springs", "cell_length"), True),
    ]
    sims = []
    for name, terms, chem_on in configs:
        t = base.copy()
        t.cell["target_length"] = np.full(t.n_cells, 60.0)
        t.cell["lambda_length"] = np.full(t.n_cells, 50.0)
        chem = None
        if chem_on:
            chem = Chemistry(AuxinGrowth(pin_prod=0.001, pin_prod_in_epidermis=0.1,
                                         pin_breakdown=0.001), rd_dt=1.0)
            chem.initial_conditions(t)
        mech = MechanicsOptions(terms=terms, criterion="fixed", max_sweeps=20) if terms else None
        sim = Simulation(t, mechanics=mech, topology=None, housekeeping=None, chemistry=chem,
                         seed=0)
        tc = time.perf_counter()
        sim.step()
        sims.append((name, sim, time.perf_counter() - tc, []))
    # Interleaved rounds: noise from other processes hits every configuration alike.
    for _ in range(steps):
        for name, sim, first, recs in sims:
            recs.append(sim.step())
    rows = []
    for name, sim, first, recs in sims:
        ts = [r["wall_s"] for r in recs]
        rows.append(dict(effects=name, cells=sim.tissue.n_cells,
                         step_ms=statistics.median(ts) * 1e3, min_ms=min(ts) * 1e3,
                         first_step_s=first, sweeps=recs[-1]["sweeps"],
                         ode_steps=recs[-1].get("ode_steps", 0)))
        log(f"  {name:38s} {rows[-1]['step_ms']:8.1f} ms/step (min {rows[-1]['min_ms']:.1f}, "
            f"first {first:.1f} s)")
    return rows


# ----------------------------------------------------------------------------- report
def recommend(chem_rows, lag_rows):
    """Pick defaults from the measurements (the rules are printed in RESULTS.md)."""
    rec = {}
    figs = ("morphogen", "venation", "auxin_growth")

    def sel(rtol):
        return [r for r in chem_rows if r["rtol"] == rtol and r["solver"] == "tsit5"
                and r["dtype"] == "float64" and r["cells"] > 100 and r["case"] in figs]

    rtols = sorted({r["rtol"] for r in chem_rows}, reverse=True)
    # Accuracy rule: loosest rtol with error <= 1e-4 (VirtualLeaf's ode_accuracy) everywhere.
    ok = [rt for rt in rtols if sel(rt) and all(r["ok"] and r["error"] <= 1e-4 for r in sel(rt))]
    rec["chemistry_rtol_accuracy_rule"] = max(ok) if ok else None
    # Cost rule: tightest rtol whose solves cost <= 2x the loosest rtol's, on every model.
    t_loose = {r["case"]: r["time_s"] for r in sel(rtols[0])}
    cheap = [rt for rt in rtols if sel(rt) and all(
        r["ok"] and r["time_s"] <= 2 * t_loose[r["case"]] for r in sel(rt))]
    rec["chemistry_rtol_cost_rule"] = min(cheap) if cheap else None
    # Mechanics: the fastest setting (time per growth step) whose tissue statistics after the
    # growth run are within 1 % (mean area, mean aspect ratio: relative; area CV: absolute)
    # of the tightly relaxed run's.
    keys = ("d_mean_area", "d_area_cv", "d_mean_aspect")
    cands = [r for r in lag_rows if r["criterion"] in ("virtualleaf", "per_node")
             and all(r[k] <= 0.01 for k in keys)]
    best = min(cands, key=lambda r: r["time_per_step_s"]) if cands else None
    rec["mechanics"] = None if best is None else dict(
        criterion=best["criterion"], energy_threshold=best["threshold"],
        mc_stepsize=best["mc_stepsize"], time_per_step_s=best["time_per_step_s"],
        sweeps_per_step=best["sweeps_per_step"])
    return rec


def report(res: dict) -> str:
    md = ["## Accuracy and cost (benchmarks/accuracy.py)\n",
          f"Machine: {res['machine']}; jax {res['jax']}, diffrax {res['diffrax']}. Timings are "
          "medians after warm-up on a shared 2-core CPU (other jobs running): noise +-20 % or "
          "more.\n"]
    if "chemistry" in res:
        rows = res["chemistry"]
        md.append("### Chemistry: work-precision (t = 0..10, error vs Dopri8 @ rtol 1e-13)\n")
        cm = res.get("chemistry_meta")
        if cm:
            md.append(f"Measured {cm['date']} (1-minute load average {cm['load_before']:.1f} "
                      f"before, {cm['load_after']:.1f} after, on 2 cores: other jobs shared "
                      "the CPU, so times and us/step are inflated and noisy; errors and step "
                      "counts do not depend on the load). The other sections may come from "
                      "other runs (results.json keeps each part's last run).\n")
        md.append("Error = max over live entries of |y - ref| / (|ref| + 1e-8); atol = 1e-3 rtol. "
                  "`FAIL` = the solver stopped (max_steps 65536 or a float32 step-size "
                  "underflow).\n")
        for case in dict.fromkeys(r["case"] for r in rows):
            sub = [dict(r, error=r["error"] if r["ok"] else "FAIL",
                        time_ms=r["time_s"] * 1e3) for r in rows if r["case"] == case]
            md.append(f"**{case}**\n")
            md.append(_table(sub, ["cells", "solver", "dtype", "rtol", "error", "steps",
                                   "rejected", "time_ms", "us_per_step"],
                             ["cells", "solver", "dtype", "rtol", "max rel. error", "steps",
                              "rejected", "time [ms]", "us/step"]))
            md.append("")
    if "mechanics" in res:
        meta = res["mechanics_meta"]
        md.append("### Mechanics: relaxation criterion, threshold and step size\n")
        md.append(f"{meta['cells']} cells / {meta['nodes']} nodes (Tutorial 1B, grown from one "
                  f"cell), one growth increment (A_T += 5), relaxed at T = 1; reference: "
                  f"{meta['ref_sweeps']} fixed sweeps (E_ref = {meta['e_ref']:.1f}). Medians "
                  "over seeds. d_* = distance of tissue statistics from the reference's "
                  "(relative for mean area and aspect ratio, absolute for the area CV).\n")
        md.append(_table(res["mechanics"], ["setting", "sweeps", "time_s", "accept_rate",
                                            "residual_energy", "d_mean_area", "d_area_cv",
                                            "d_mean_aspect"],
                         ["setting", "sweeps", "time [s]", "accept", "E - E_ref",
                          "d mean area", "d area CV", "d mean AR"]))
        md.append("")
    if "growth_lag" in res:
        gm = res["growth_lag_meta"]
        md.append("### Mechanics: lag behind a tightly relaxed run during growth\n")
        md.append(f"{gm['n_steps']} growth increments (A_T += 5, fixed topology), each followed "
                  f"by one relaxation of the setting; reference: {gm['ref_per']} fixed sweeps per "
                  f"increment and {gm['ref_final']} more at the end. Distances of the final "
                  "tissue's statistics from the reference's.\n")
        md.append(_table(res["growth_lag"], ["setting", "sweeps_per_step", "time_per_step_s",
                                             "residual_energy", "d_mean_area", "d_area_cv",
                                             "d_mean_aspect"],
                         ["setting", "sweeps / step", "time / step [s]", "E - E_ref",
                          "d mean area", "d area CV", "d mean AR"]))
        md.append("")
    if "checkerboard" in res:
        md.append("### Checkerboard against sequential sweeps\n")
        md.append(_table(res["checkerboard"], ["mode", "colours", "nodes", "ns_per_proposal",
                                               "first_call_s", "energy_after",
                                               "energy_spread"],
                         ["sweep", "colours", "nodes", "ns / proposal", "first call [s]",
                          f"E after {res['checkerboard'][0]['energy_sweeps']} sweeps "
                          "(median of 3 seeds)", "spread over seeds"]))
        md.append("")
    if "effects" in res:
        md.append("### Cost of each effect per growth step (static tissue)\n")
        md.append("Mechanics = 20 fixed sweeps; chemistry = auxin_growth over rd_dt = 1 "
                  "(Tsit5, rtol 1e-6).\n")
        md.append(_table(res["effects"], ["effects", "cells", "step_ms", "min_ms", "sweeps",
                                          "ode_steps", "first_step_s"],
                         ["effects", "cells", "ms / step (median)", "min", "sweeps", "ODE steps",
                          "first step (compile) [s]"]))
        md.append("")
    if "recommendation" in res:
        rec = res["recommendation"]
        md.append("### Recommended defaults (from these measurements)\n")
        ra, rc = rec.get("chemistry_rtol_accuracy_rule"), rec.get("chemistry_rtol_cost_rule")
        md.append(f"- Chemistry: Tsit5, float64. Loosest rtol with max error <= 1e-4 on the three "
                  f"figure models: {_fmt(ra)}; tightest rtol costing <= 2x the loosest rtol's "
                  f"solve: {_fmt(rc)} (atol = 1e-3 rtol in these runs). Kvaerno5 only for stiff "
                  "problems on small tissues (dense Jacobian).")
        m = rec.get("mechanics")
        if m:
            md.append(f"- Mechanics: criterion = \"{m['criterion']}\", energy_threshold = "
                      f"{m['energy_threshold']:g}, mc_stepsize = {m['mc_stepsize']:g}: the fastest "
                      "setting (time per growth step) whose tissue statistics after the growth "
                      "run are within 1 % of the tightly relaxed run's.")
        else:
            md.append("- Mechanics: no setting met the 1 % rule (see the growth-lag table).")
        md.append("")
    return "\n".join(md)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--only", default="chemistry,mechanics,effects")
    ap.add_argument("--out", default=str(HERE / "accuracy"))
    a = ap.parse_args(argv)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    parts = set(a.only.split(","))
    t_start = time.perf_counter()

    def log(msg):
        print(f"[{time.perf_counter() - t_start:7.1f} s] {msg}", file=sys.stderr, flush=True)

    import diffrax
    import jax

    import jaxleaf  # noqa: F401  (x64)

    res_path = out / "results.json"
    res = json.loads(res_path.read_text()) if res_path.exists() else {}
    res.update(machine=f"{platform.machine()}, {os.cpu_count()} cores, {jax.default_backend()}",
               jax=jax.__version__, diffrax=diffrax.__version__, quick=a.quick)
    if "chemistry" in parts:
        log("chemistry work-precision")
        meta = dict(date=time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
                    load_before=os.getloadavg()[0])
        res["chemistry"] = chemistry_bench(a.quick, log)
        # each part may be rerun alone (--only): its own date and machine load, so timings of
        # different runs are never read as one
        res["chemistry_meta"] = dict(meta, load_after=os.getloadavg()[0])
        _write_csv(out / "chemistry.csv", res["chemistry"])
        plot_chemistry(res["chemistry"], out / "work_precision.png")
    if "mechanics" in parts:
        log("mechanics: relaxation criteria")
        res["mechanics"], res["mechanics_meta"] = mechanics_bench(a.quick, out, log)
        log("mechanics: lag during growth")
        res["growth_lag"], res["growth_lag_meta"] = growth_lag_bench(a.quick, out, log)
        _write_csv(out / "growth_lag.csv", res["growth_lag"])
        log("mechanics: checkerboard vs sequential")
        res["checkerboard"] = checkerboard_bench(a.quick, out, log)
        _write_csv(out / "mechanics.csv", res["mechanics"])
        _write_csv(out / "checkerboard.csv", res["checkerboard"])
        plot_mechanics(res["mechanics"], res["mechanics_meta"], out / "mechanics.png")
    if "effects" in parts:
        log("effects: cost per growth step")
        res["effects"] = effects_bench(a.quick, out, log)
        _write_csv(out / "effects.csv", res["effects"])
    if "chemistry" in res and "mechanics" in res:
        res["recommendation"] = recommend(res["chemistry"], res["growth_lag"])
    res["total_s"] = time.perf_counter() - t_start
    tmp = res_path.with_name(".results.json.tmp")
    tmp.write_text(json.dumps(res, indent=1, default=float))
    tmp.replace(res_path)
    md = report(res)
    (out / "RESULTS.md").write_text(md + "\n")
    print(md)
    log("done")


if __name__ == "__main__":
    main()
