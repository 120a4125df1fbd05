"""The README's shape-fit figure and its numbers (issue #20).

    .venv/bin/python docs/make_shape_fit_figure.py [--points 15]

Runs the shipped fit ``configs/fit_shape.toml`` (lambda_length and rel_perimeter_stiffness from
2 % noisy areas and aspect ratios of a 219-cell tissue grown by jaxleaf, from a factor-3 start)
exactly as ``jaxleaf fit`` does, then evaluates the loss along each parameter (+-4 standard errors)
with the other held at its fitted value (a slice of the loss: every point is a tissue polished
to its equilibrium).
Writes ``docs/images/fit_shape.png`` and ``benchmarks/results/fit_shape.json`` (fitted values,
standard errors, iterations, chi-square, the slices' 95 % intervals (Delta chi-square 3.84),
wall times, the machine and the commit).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def _interval(grid, d2, level=3.84):
    """Where the slice crosses ``level`` on each side of its minimum (linear interpolation in
    the grid's coordinate), or NaN (open)."""
    import numpy as np

    i = int(np.argmin(d2))
    lo = hi = float("nan")
    for j in range(i, 0, -1):
        if d2[j - 1] >= level > d2[j]:
            f = (level - d2[j]) / (d2[j - 1] - d2[j])
            lo = float(grid[j] + f * (grid[j - 1] - grid[j]))
            break
    for j in range(i, len(grid) - 1):
        if d2[j + 1] >= level > d2[j]:
            f = (level - d2[j]) / (d2[j + 1] - d2[j])
            hi = float(grid[j] + f * (grid[j + 1] - grid[j]))
            break
    return lo, hi


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points", type=int, default=15)
    a = ap.parse_args(argv)
    import jaxleaf

    jaxleaf.enable_x64()  # the fit is float64 only, as with `jaxleaf fit`
    import equinox as eqx
    import jax.numpy as jnp
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np
    from matplotlib.collections import PolyCollection

    from jaxleaf.fitting.cli import run_fit
    from jaxleaf.fitting.config import _shape_inputs, load_fit

    cfg = load_fit(REPO / "configs" / "fit_shape.toml")
    truth = cfg.synthetic["truth"]
    t0 = time.perf_counter()
    res = run_fit(cfg, progress=True)
    fit_s = time.perf_counter() - t0
    problem = res.problem
    dev, tg = res.targets
    n_obs = int(np.sum(tg.mask))
    value = eqx.filter_jit(problem.value)
    chi2_min = float(value(jnp.asarray(res.u), dev)) * n_obs
    slices = {}
    t0 = time.perf_counter()
    for i, name in enumerate(res.names):
        w = 4 * res.uncertainty.stderr_u[i]  # +-4 standard errors (log space)
        grid = res.values[i] * np.exp(np.linspace(-w, w, a.points))
        d2 = []
        for v in grid:
            u = np.array(res.u, float)
            u[i] = problem.specs[i].to_u(v)
            d2.append(float(value(jnp.asarray(u), dev)) * n_obs - chi2_min)
        d2 = np.asarray(d2)
        slices[name] = dict(grid=grid.tolist(), delta_chi2=d2.tolist(),
                            interval_95=_interval(grid, d2))
    slice_s = time.perf_counter() - t0
    tissue, _, _ = _shape_inputs(cfg)
    fig, ax = plt.subplots(1, 4, figsize=(15, 3.6), dpi=110)
    obs = np.full(tissue.n_cells, np.nan)
    rows = tg.rows
    k_area = list(res.chem_names).index("area")
    sel = rows[:, 2] == k_area
    obs[rows[sel, 1]] = res.observed[sel]
    polys = [tissue.pos[r] for r in tissue.cells]
    pc = PolyCollection(polys, array=obs, cmap="viridis", edgecolor="k", linewidth=0.3)
    ax[0].add_collection(pc)
    ax[0].autoscale()
    ax[0].set_aspect("equal")
    ax[0].axis("off")
    fig.colorbar(pc, ax=ax[0], shrink=0.8, label="observed area")
    ax[0].set_title(f"{tissue.n_cells} cells (grown by jaxleaf)")
    for k, name in enumerate(res.chem_names):
        s = rows[:, 2] == k
        ax[1].scatter(res.observed[s] / np.mean(res.observed[s]),
                      res.predicted[s] / np.mean(res.observed[s]), s=6, alpha=0.6,
                      label=name.replace("_", " "))
    ax[1].plot([0.6, 1.6], [0.6, 1.6], "k--", lw=0.8)
    ax[1].set_xlabel("observed / mean")
    ax[1].set_ylabel("predicted / mean")
    ax[1].legend(fontsize=8)
    ax[1].set_title(f"fit: {res.steps} LM iterations, {res.stopped}")
    for j, name in enumerate(res.names):
        sl = slices[name]
        axx = ax[2 + j]
        axx.plot(sl["grid"], sl["delta_chi2"], "o-", ms=3)
        axx.axhline(3.84, color="grey", lw=0.8, ls=":")
        axx.axvline(truth[name], color="C3", lw=1, label="truth")
        se = res.uncertainty.stderr[j]
        axx.axvspan(res.values[j] - 1.96 * se, res.values[j] + 1.96 * se, color="C0",
                    alpha=0.15, label="fit +- 1.96 s.e.")
        axx.set_xlabel(name)
        axx.set_ylabel("Delta chi-square (slice)")
        axx.set_title(f"start {res.start[j]:.3g}, fit {res.values[j]:.4g} +- {se:.2g}")
        axx.legend(fontsize=7)
    fig.tight_layout()
    png = REPO / "docs" / "images" / "fit_shape.png"
    fig.savefig(png)
    plt.close(fig)
    commit = subprocess.run(["git", "-C", str(REPO), "rev-parse", "--short", "HEAD"],
                            capture_output=True, text=True).stdout.strip()
    out = dict(config="configs/fit_shape.toml", truth=truth,
               start=dict(zip(res.names, map(float, res.start))),
               values=dict(zip(res.names, map(float, res.values))),
               stderr=dict(zip(res.names, map(float, res.uncertainty.stderr))),
               z=dict(zip(res.names, [abs(float(v) - truth[n]) / float(s) for n, v, s in
                                      zip(res.names, res.values, res.uncertainty.stderr)])),
               correlation=float(res.uncertainty.correlation[0, 1]),
               iterations=res.steps, stopped=res.stopped, solver=res.solver,
               chi2_per_dof=float(res.uncertainty.chi2_per_dof), n_obs=n_obs,
               cells=tissue.n_cells, fit_wall_s=fit_s, slice_wall_s=slice_s, slices=slices,
               machine=f"{platform.machine()} {os.cpu_count()} CPUs, load "
                       f"{os.getloadavg()[0]:.1f}", commit=commit,
               date=time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()))
    jpath = REPO / "benchmarks" / "results" / "fit_shape.json"
    jpath.write_text(json.dumps(out, indent=1) + "\n")
    print(res.summary())
    print(f"wrote {png} and {jpath}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
