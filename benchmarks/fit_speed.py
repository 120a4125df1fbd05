"""Iterations and wall time to converge: Levenberg-Marquardt vs BFGS vs Adam on the shipped Fig. 3
(configs/fit_morphogen.toml) and Fig. 5 (configs/fit_auxin_transport.toml) fits; and the check
that the default fit of every shipped fit config stops "converged" at the optimum (loss within
1e-6 relative of a 10x-longer run with 1000x tighter tolerances).

    .venv/bin/python benchmarks/fit_speed.py [--out benchmarks/results/fit_speed.json]
        [--repeats 3] [--only speed|configs]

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

REPO = Path(__file__).resolve().parents[1]

SOLVERS = {
    "lm": dict(optimizer="lm", steps=100),
    "bfgs": dict(optimizer="bfgs", steps=400),
    "adam": dict(optimizer="adam", steps=400, learning_rate=0.1, tol=1e-9),
}


def _load(name):
    from jaxleaf._fit_cli import load_fit, prepare

    cfg = load_fit(REPO / "configs" / f"{name}.toml")
    model, source, chem = prepare(cfg)
    return cfg, model, source, chem


def speed(repeats: int) -> list:
    from jaxleaf._fit import fit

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


def configs() -> list:
    """Default fit of each shipped config vs a 10x-longer, 1000x tighter run."""
    from jaxleaf._fit_cli import load_fit, run_fit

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


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(REPO / "benchmarks" / "results" / "fit_speed.json"))
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--only", choices=("speed", "configs"))
    a = ap.parse_args(argv)
    import jax

    import jaxleaf  # noqa: F401

    out = Path(a.out)
    prev = json.loads(out.read_text()) if out.is_file() else {}
    result = dict(prev)
    result["machine"] = dict(platform=platform.platform(), machine=platform.machine(),
                             cpus=os.cpu_count(), devices=[str(d) for d in jax.devices()],
                             jax=jax.__version__, python=sys.version.split()[0],
                             note="2-core x86_64 CPU, no GPU, shared with other work")
    result["date"] = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
    if a.only in (None, "speed"):
        result["speed"] = speed(a.repeats)
    if a.only in (None, "configs"):
        result["configs"] = configs()
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=1) + "\n")
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
