"""Iterations and wall time to converge: Levenberg-Marquardt vs BFGS vs Adam on the shipped Fig. 3
(configs/fit_morphogen.toml) and Fig. 5 (configs/fit_auxin_transport.toml) fits; and the check
that the default fit of every shipped fit config stops "converged" at the optimum (loss within
1e-6 relative of a 10x-longer run with 1000x tighter tolerances); and the recovery / coverage
counts of 20 noisy data sets (the procedure of the tests, numbers recorded).

    .venv/bin/python benchmarks/fit_speed.py [--out benchmarks/results/fit_speed.json]
        [--repeats 3] [--only speed|optx_lm|configs|coverage|identifiability]

Per fit: the first call (compile + run) and the median of ``repeats`` further calls (run only:
every program is compiled by then), so compile time = first - run. Adam: the optax defaults of a
fit file before issue 17 (peak learning rate 0.1, warm-up cosine, 400 steps, stalled-loss rule
tol 1e-9). The optimum each solver is compared with is the LM fit's. Uncertainty and profiles
are off (they are the same for every solver).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

# jaxleaf leaves float64 off at import now: JAX reads this when it is first imported (here and
# in the child processes), whichever jaxleaf --src points at
os.environ.setdefault("JAX_ENABLE_X64", "1")

REPO = Path(__file__).resolve().parents[1]

SOLVERS = {
    "lm": dict(optimizer="lm", steps=100),
    "bfgs": dict(optimizer="bfgs", steps=400),
    "adam": dict(optimizer="adam", steps=400, learning_rate=0.1, tol=1e-9),
}


def _load(name):
    from jaxleaf.fitting.config import load_fit, prepare

    cfg = load_fit(REPO / "configs" / f"{name}.toml")
    model, source, chem = prepare(cfg)
    return cfg, model, source, chem


def speed(repeats: int) -> list:
    from jaxleaf.fitting import fit

    rows = []
    for fig, name in (("Fig. 3 morphogen", "fit_morphogen"),
                      ("Fig. 5 PIN transport", "fit_auxin_transport")):
        cfg, model, source, chem = _load(name)
        ref = None
        for solver, kw in SOLVERS.items():
            def once():
                t0 = time.perf_counter()
                r = fit(model, source, cfg.data_file, cfg.fit["params"], chemistry=chem,
                        uncertainty=False, **kw)
                return r, time.perf_counter() - t0

            r, first = once()
            runs = [once()[1] for _ in range(repeats)]
            run = statistics.median(runs)
            if ref is None:
                ref = r
            row = dict(fit=fig, config=f"configs/{name}.toml", solver=solver,
                       settings={k: v for k, v in kw.items() if k != "optimizer"},
                       iterations=r.steps, stopped=r.stopped, loss=r.loss,
                       loss_rel_to_lm=(r.loss - ref.loss) / ref.loss,
                       values=dict(zip(r.names, map(float, r.values))),
                       scaled_gradient=r.convergence.grad, last_step=r.convergence.step,
                       first_call_s=round(first, 3), run_s=round(run, 3),
                       run_s_all=[round(x, 3) for x in runs],
                       compile_s=round(first - run, 3),
                       run_s_per_iteration=round(run / max(r.steps, 1), 4))
            rows.append(row)
            print(json.dumps(row), flush=True)
    return rows


def optx_lm(repeats: int) -> list:
    """optimistix.LevenbergMarquardt through ``optimistix.least_squares`` (one jitted solve,
    forward-mode Jacobian, rtol = atol = 1e-8) on the same residuals, for comparison with
    jaxleaf's own LM (host-side damping, one jitted residual + Jacobian evaluation per
    iteration)."""
    import dataclasses

    import equinox as eqx
    import jax
    import jax.numpy as jnp
    import numpy as np
    import optimistix as optx

    from jaxleaf.fitting.data import _device_targets
    from jaxleaf.fitting.params import _starts, _theta, get_values
    from jaxleaf.fitting.problem import setup

    @eqx.filter_jit
    def solve(u0, dev, fwd):
        def fn(u, args):
            return fwd.residuals(u, args)[0].reshape(-1)

        return optx.least_squares(fn, optx.LevenbergMarquardt(rtol=1e-8, atol=1e-8), u0,
                                  args=dev, options={"jac": "fwd"}, max_steps=100, throw=False)

    rows = []
    for fig, name in (("Fig. 3 morphogen", "fit_morphogen"),
                      ("Fig. 5 PIN transport", "fit_auxin_transport")):
        cfg, model, source, chem = _load(name)
        problem, tg = setup(model, source, cfg.data_file, cfg.fit["params"], chemistry=chem)
        dev = _device_targets(tg)
        fwd = dataclasses.replace(problem, adjoint="forward")
        u0 = jnp.asarray(_starts(problem.specs, get_values(problem.model, problem.specs)))
        times, sol = [], None
        for _ in range(repeats + 1):
            t0 = time.perf_counter()
            sol = solve(u0, dev, fwd)
            jax.block_until_ready(sol.value)
            times.append(time.perf_counter() - t0)
        r = np.asarray(fwd.residuals(sol.value, dev)[0]).ravel()
        n = int(np.sum(tg.mask))
        run = statistics.median(times[1:])
        row = dict(fit=fig, config=f"configs/{name}.toml", solver="optimistix.LevenbergMarquardt",
                   iterations=int(sol.stats["num_steps"]),
                   result="successful" if sol.result == optx.RESULTS.successful
                   else str(sol.result),
                   loss=float(r @ r / n),
                   values=dict(zip([s.name for s in problem.specs],
                                   map(float, np.asarray(_theta(problem.specs, sol.value))))),
                   first_call_s=round(times[0], 3), run_s=round(run, 3),
                   compile_s=round(times[0] - run, 3))
        rows.append(row)
        print(json.dumps(row), flush=True)
    return rows


def configs() -> list:
    """Default fit of each shipped config vs a 10x-longer, 1000x tighter run."""
    from jaxleaf.fitting.cli import run_fit
    from jaxleaf.fitting.config import load_fit

    rows = []
    for path in sorted((REPO / "configs").glob("fit_*.toml")):
        res = {}
        steps = load_fit(path).fit["steps"]
        for label, sets in (("default", ["fit.profile=[]"]),
                            ("long", ["fit.profile=[]", f"fit.steps={10 * steps}",
                                      "fit.gtol=1e-9", "fit.xtol=1e-9"])):
            cfg = load_fit(path, sets)
            t0 = time.perf_counter()
            r = run_fit(cfg, progress=False)
            res[label] = (r, time.perf_counter() - t0, cfg.fit["steps"])
        d, ld = res["default"][0], res["long"][0]
        row = dict(config=f"configs/{path.name}", solver=d.solver,
                   default=dict(steps_allowed=res["default"][2], iterations=d.steps,
                                stopped=d.stopped, loss=d.loss, wall_s=round(res["default"][1], 2),
                                values=dict(zip(d.names, map(float, d.values))),
                                scaled_gradient=d.convergence.grad, last_step=d.convergence.step),
                   long=dict(steps_allowed=res["long"][2], iterations=ld.steps,
                             stopped=ld.stopped, loss=ld.loss, gtol=1e-9, xtol=1e-9,
                             values=dict(zip(ld.names, map(float, ld.values)))),
                   loss_rel_diff=abs(d.loss - ld.loss) / abs(ld.loss),
                   within_1e_6=bool(abs(d.loss - ld.loss) <= 1e-6 * abs(ld.loss)),
                   chi2_per_dof=d.uncertainty.chi2_per_dof if d.uncertainty else None)
        rows.append(row)
        print(json.dumps(row), flush=True)
    return rows


def coverage(n_seeds: int = 20) -> list:
    """The procedure of tests/fitting/test_fit.py::test_recovery_within_4_se_and_2_se_coverage, with
    the counts recorded: ``n_seeds`` data sets (2 % multiplicative noise, sigma column) made by
    ``jaxleaf.integrate`` at the truth, fitted at once from the config's start."""
    import numpy as np

    import jaxleaf
    from jaxleaf import pack
    from jaxleaf.chemistry.solver import Chemistry
    from jaxleaf.fitting import fit_batch
    from jaxleaf.models import get_model

    rows = []
    for fig, name, truth, chemical in (
            ("Fig. 3 morphogen", "fit_morphogen", {"D": [1.1], "aux_breakdown": 0.08},
             "morphogen"),
            ("Fig. 5 PIN transport", "fit_auxin_transport",
             {"transport": 0.36, "D": [0.01, 0.0]}, "auxin")):
        cfg, model, tissue, chem = _load(name)
        merged = dict(cfg.scene.data.get("model", {}))
        merged.update(truth)
        true_model = get_model(model.name).from_params(merged)
        times = [float(x) for x in cfg.synthetic["times"]]
        ch = Chemistry(true_model)
        state = pack(tissue, headroom=1.0)
        fields = ch.fields(tissue, state.graph.cell_mask.shape[0])
        c, w, t0 = state.data.chem, state.data.wall_chem, float(tissue.time)
        k = list(true_model.cell_chemicals).index(chemical)
        clean = []
        for t1 in times:
            sol = jaxleaf.integrate(true_model, state, t1, t0=t0, chem=c, wall_chem=w,
                                    fields=fields, rtol=1e-11, atol=1e-14, max_steps=1 << 16)
            c, w, t0 = sol.chem, sol.wall_chem, t1
            clean.append(np.asarray(c)[: tissue.n_cells, k])
        clean = np.asarray(clean)
        T, n = clean.shape
        data = []
        for s in range(n_seeds):
            rng = np.random.default_rng(100 + s)
            data.append({"time": np.repeat(times, n), "cell": np.tile(np.arange(n), T),
                         "chemical": np.asarray([chemical] * (T * n), object),
                         "value": (clean * (1 + 0.02 * rng.standard_normal(clean.shape))).ravel(),
                         "sigma": 0.02 * np.abs(clean).ravel()})
        t_start = time.perf_counter()
        res = fit_batch(model, tissue, None, cfg.fit["params"], datasets=data, chemistry=chem)
        wall = time.perf_counter() - t_start
        true = np.asarray([v[0] if isinstance(v, list) else v for v in truth.values()])
        vals = np.stack([r.values for r in res])
        se = np.stack([r.uncertainty.stderr for r in res])
        z = np.abs(vals - true) / se
        row = dict(fit=fig, config=f"configs/{name}.toml", truth=truth, seeds=n_seeds,
                   noise="2 % multiplicative, sigma column", params=list(res[0].names),
                   converged=sum(r.converged for r in res),
                   iterations=[r.steps for r in res],
                   max_z_first_10=[float(x) for x in z[:10].max(axis=0)],
                   covered_2se=[int(x) for x in (z < 2).sum(axis=0)],
                   rel_stderr_median=[float(x) for x in np.median(se / true, axis=0)],
                   chi2_per_dof_mean=float(np.mean([r.uncertainty.chi2_per_dof for r in res])),
                   wall_s_with_compile=round(wall, 2))
        rows.append(row)
        print(json.dumps(row), flush=True)
    return rows


def identifiability() -> dict:
    """The README's non-identifiable pair: the Fig. 5 data fitted for transport and k1 (D at its
    true value 0.01), from transport 0.5, with both profiled."""
    import math

    from jaxleaf.fitting.cli import run_fit
    from jaxleaf.fitting.config import load_fit

    sets = ["model.transport=0.5", "model.D=[0.01, 0.0]", 'fit.params=["transport", "k1"]',
            'fit.profile=["transport", "k1"]']
    r = run_fit(load_fit(REPO / "configs" / "fit_auxin_transport.toml", sets), progress=False)
    unc = r.uncertainty
    row = dict(config="configs/fit_auxin_transport.toml", sets=sets, stopped=r.stopped,
               iterations=r.steps, values=dict(zip(r.names, map(float, r.values))),
               rel_stderr=dict(zip(r.names, map(float, unc.stderr / r.values))),
               identifiable=dict(zip(r.names, map(bool, unc.identifiable))),
               correlation=float(unc.correlation[0, 1]), chi2_per_dof=unc.chi2_per_dof,
               profile_intervals={k: [None if not math.isfinite(x) else x
                                      for x in v["interval"]] for k, v in r.profiles.items()},
               max_delta_chi2_on_grid={k: float(max(v["delta_chi2"]))
                                       for k, v in r.profiles.items()},
               warnings=r.warnings())
    print(json.dumps(row), flush=True)
    return row


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(REPO / "benchmarks" / "results" / "fit_speed.json"))
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--only", choices=("speed", "optx_lm", "configs", "coverage",
                                            "identifiability"))
    a = ap.parse_args(argv)
    import jax

    import jaxleaf  # noqa: F401

    out = Path(a.out)
    prev = json.loads(out.read_text()) if out.is_file() else {}
    result = dict(prev)
    result["machine"] = dict(platform=platform.platform(), machine=platform.machine(),
                             cpus=os.cpu_count(), devices=[str(d) for d in jax.devices()],
                             jax=jax.__version__, python=sys.version.split()[0],
                             load_average_at_start=os.getloadavg(),
                             note="2-core x86_64 CPU, no GPU, shared with other work")
    result["date"] = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
    sections = {"speed": lambda: speed(a.repeats), "optimistix_lm": lambda: optx_lm(a.repeats),
                "configs": configs, "coverage": coverage, "identifiability": identifiability}
    for key, run in sections.items():
        if a.only in (None, key, "optx_lm" if key == "optimistix_lm" else key):
            t0 = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
            result[key] = run()
            result.setdefault("section_dates", {})[key] = dict(
                start=t0, load_average_at_end=os.getloadavg())
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=1) + "\n")
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
