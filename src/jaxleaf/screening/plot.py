"""``DIR/plot.png`` of a screen: a heatmap of one metric over two parameters, or lines over one."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .spec import ScreenSpec


def plot_results(rows: list, spec: ScreenSpec, path: Path, metric: str | None = None):
    """Heatmap of ``metric`` over two parameters (mean over seeds; random/lhs: a scatter), or
    lines over one parameter (one line per seed and the mean). Failed members are left blank."""
    from matplotlib.figure import Figure  # no pyplot: leaves the caller's backend alone

    plot = dict(spec.plot)
    keys = spec.param_keys
    skip = {"member", "seed", "status", "steps", "wall_s"} | set(keys)
    mcols = [k for r in rows for k in r if k not in skip]
    metric = metric or plot.get("metric") or (mcols[0] if mcols else None)
    fig = Figure(figsize=(5.5, 4.2), dpi=100)
    ax = fig.subplots()
    ok = [r for r in rows if r.get("status") == "ok"]

    def hv(v):  # vector parameters (lists) plot as categories
        return str(v) if isinstance(v, list) else v

    def uniq(k):
        vals = list(dict.fromkeys(hv(r[k]) for r in rows))
        return sorted(vals) if all(isinstance(v, (int, float)) for v in vals) else vals

    def label(v):
        return f"{v:g}" if isinstance(v, float) else str(v)

    def val(r):
        v = r.get(metric)
        return float(v) if isinstance(v, (int, float)) else np.nan

    if metric is None or not keys:
        ax.text(0.5, 0.5, "nothing to plot", ha="center")
    elif len(keys) == 1 or plot.get("y") is None and len(keys) == 1:
        x = plot.get("x", keys[0])
        xs = uniq(x)
        numeric = all(isinstance(v, (int, float)) for v in xs)
        pos = {v: (v if numeric else i) for i, v in enumerate(xs)}
        for s in sorted({r["seed"] for r in rows}):
            pts = sorted((pos[hv(r[x])], val(r)) for r in ok if r["seed"] == s)
            if pts:
                ax.plot(*zip(*pts), "o-", alpha=0.5, lw=1, label=f"seed {s}")
        xo = [v for v in xs if any(hv(r[x]) == v for r in ok)]
        mean = [np.nanmean([val(r) for r in ok if hv(r[x]) == v]) for v in xo]
        if xo:
            ax.plot([pos[v] for v in xo], mean, "k-", lw=2.5, label="mean")
        if not numeric:
            ax.set_xticks(range(len(xs)), [label(v) for v in xs], rotation=30, fontsize=7)
        ax.set_xlabel(x)
        ax.set_ylabel(metric)
        ax.legend(fontsize=7)
    else:
        x = plot.get("x", keys[0])
        y = plot.get("y", next(k for k in keys if k != x))
        if spec.method == "grid":
            xs, ys = uniq(x), uniq(y)
            grid = np.full((len(ys), len(xs)), np.nan)
            for i, yv in enumerate(ys):
                for j, xv in enumerate(xs):
                    v = [val(r) for r in ok if hv(r[x]) == xv and hv(r[y]) == yv]
                    if v and np.isfinite(v).any():
                        grid[i, j] = np.nanmean(v)
            im = ax.imshow(np.ma.masked_invalid(grid), origin="lower", aspect="auto",
                           cmap="viridis")
            ax.set_xticks(range(len(xs)), [label(v) for v in xs], rotation=45, fontsize=7)
            ax.set_yticks(range(len(ys)), [label(v) for v in ys], fontsize=7)
        else:
            im = ax.scatter([r[x] for r in ok], [r[y] for r in ok], c=[val(r) for r in ok],
                            cmap="viridis", s=40)
        fig.colorbar(im, ax=ax, label=metric)
        ax.set_xlabel(x)
        ax.set_ylabel(y)
    n_bad = len(rows) - len(ok)
    ax.set_title(f"{Path(spec.path).stem}: {metric}" + (f" ({n_bad} not ok)" if n_bad else ""),
                 fontsize=9)
    fig.tight_layout()
    fig.savefig(path)
    return path


__all__ = ["plot_results"]
