"""Profile-likelihood intervals of fitted parameters (:func:`profile`), beside the Gauss-Newton
ones of :class:`jaxleaf.fitting.uncertainty.Uncertainty`.

For a parameter ``p`` the profile is, on a grid of fixed values of ``p``, the smallest weighted
sum of squares over the other parameters (Levenberg-Marquardt with ``p`` held, all grid points
one ``vmap`` ped batch started from the optimum), as ``Delta chi^2 = (SSR(p) - SSR_min) / s^2``
(``s^2 = 1`` when the data give ``sigma``, else ``SSR_min / dof``). The 95 % interval is where
``Delta chi^2 <= 3.84`` (chi-square, 1 degree of freedom; Venzon & Moolgavkar 1988). For a linear
model it equals the Gauss-Newton interval ``value +- 1.96 s.e.``; where the two differ the
curvature estimate is not to be trusted, and a profile that stays flat (never reaches 3.84) shows
a parameter the data do not determine: its partner compensates (e.g. transport vs k1).
"""

from __future__ import annotations

import math

import numpy as np

from .errors import FitError
from .params import _theta
from .solve import GTOL, XTOL, lm

CHI2_95 = 3.841458820694124  # chi-square quantile, 1 degree of freedom, 0.95


def profile(res, names, *, points: int = 13, span: float = 4.0, max_u_span: float = 3.0,
            steps: int = 60, gtol: float | None = None, xtol: float | None = None,
            progress: bool = False, stream=None) -> dict:
    """Profiles of ``names`` (one or two fitted parameters) around the converged fit ``res``.

    The grid: ``points`` values of the transformed parameter within ``span`` Gauss-Newton
    standard errors of the optimum (at most ``max_u_span`` in the transformed space, a factor
    e^3 for a log rate). Returns ``{name: {"theta" (points,), "delta_chi2" (points,),
    "converged" (points,) bool, "interval" (lo, hi) (NaN where the profile does not reach 3.84
    inside the grid), "gn_interval" (lo, hi), "value", "stderr"}}``.
    """
    import jax.numpy as jnp

    if res.problem is None or res.uncertainty is None:
        raise FitError("profiles need a fit result with its problem and uncertainty",
                       "fit.profile")
    problem = res.problem
    dev, tg = res.targets
    unc = res.uncertainty
    idx = [list(res.names).index(n) for n in names]
    P = len(res.names)
    grids, U, fixed = [], [], []
    for i in idx:
        se = float(unc.stderr_u[i])
        half = min(span * se, max_u_span) if math.isfinite(se) and se > 0 else max_u_span
        z = np.linspace(-half, half, int(points))
        grids.append(z)
        for dz in z:
            u = np.array(res.u, float)
            u[i] += dz
            U.append(u)
            f = np.zeros(P, bool)
            f[i] = True
            fixed.append(f)
    U, fixed = np.asarray(U), np.asarray(fixed)
    out = lm(problem, U, dev, False, steps, gtol=gtol or GTOL, xtol=xtol or XTOL, fixed=fixed)
    ssr_min = _ssr(res)
    s2 = 1.0 if unc.sigma_given else ssr_min / unc.dof
    k = 0
    result = {}
    for j, i in enumerate(idx):
        n = len(grids[j])
        ssr = np.where(out.ok[k:k + n], out.ssr[k:k + n], np.nan)
        conv = np.asarray([c.converged for c in out.conv[k:k + n]])
        theta = np.asarray([float(_theta(problem.specs, jnp.asarray(u))[i])
                            for u in U[k:k + n]])
        delta = (ssr - ssr_min) / s2
        value, se = float(res.values[i]), float(unc.stderr[i])
        result[res.names[i]] = dict(theta=theta, delta_chi2=delta, converged=conv,
                                    interval=_crossings(theta, delta, n // 2),
                                    gn_interval=(value - 1.96 * se, value + 1.96 * se),
                                    value=value, stderr=se)
        k += n
    return result


def _ssr(res) -> float:
    """The weighted sum of squares at the optimum, from the loss."""
    n = int(np.sum(res.targets[1].mask))
    if res.loss_name == "sse":
        return float(res.loss)
    return float(res.loss) * n


def _crossings(theta, delta, mid) -> tuple:
    """Where ``delta`` crosses ``CHI2_95`` left and right of the grid's middle (linear
    interpolation; NaN where it does not within the grid)."""
    def side(rng):
        prev = mid
        for j in rng:
            if not np.isfinite(delta[j]):
                return math.nan
            if delta[j] >= CHI2_95:
                a, b = delta[prev], delta[j]
                f = (CHI2_95 - a) / (b - a) if b != a else 0.0
                return float(theta[prev] + f * (theta[j] - theta[prev]))
            prev = j
        return math.nan

    return side(range(mid - 1, -1, -1)), side(range(mid + 1, len(theta)))


def plot_profiles(profiles: dict, path, title: str | None = None):
    """One panel per profiled parameter: the profile ``Delta chi^2`` (points: converged
    re-fits, crosses: not converged), the Gauss-Newton parabola ``((theta - value) / s.e.)^2``,
    the 3.84 line and both 95 % intervals."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    n = len(profiles)
    fig, axes = plt.subplots(1, n, figsize=(4.6 * n, 3.6), dpi=110, squeeze=False)
    for ax, (name, p) in zip(axes[0], profiles.items()):
        th, d, c = p["theta"], p["delta_chi2"], p["converged"]
        fine = np.linspace(th.min(), th.max(), 200)
        ax.plot(fine, ((fine - p["value"]) / p["stderr"]) ** 2, "C1--", lw=1.2,
                label="Gauss-Newton (quadratic)")
        ax.plot(th, d, "C0-", lw=1.0)
        ax.plot(th[c], d[c], "C0o", ms=4, label="profile (re-fitted)")
        if (~c).any():
            ax.plot(th[~c], d[~c], "rx", ms=6, label="re-fit not converged")
        ax.axhline(CHI2_95, color="0.4", lw=0.8, ls=":")
        ax.text(th.min(), CHI2_95, " 95 %", va="bottom", fontsize=8, color="0.3")
        for (lo, hi), col in ((p["interval"], "C0"), (p["gn_interval"], "C1")):
            for x in (lo, hi):
                if math.isfinite(x):
                    ax.axvline(x, color=col, lw=0.8, alpha=0.7)
        lo, hi = (f"{x:.4g}" if math.isfinite(x) else "open" for x in p["interval"])
        glo, ghi = p["gn_interval"]
        ax.set_title(f"{name}: profile 95 % [{lo}, {hi}]\nGauss-Newton [{glo:.4g}, {ghi:.4g}]",
                     fontsize=9)
        ax.set_xlabel(name)
        ax.xaxis.set_major_locator(plt.MaxNLocator(5))
        ax.set_ylabel("Delta chi-square")
        top = np.nanmax(np.concatenate([d[np.isfinite(d)], [CHI2_95 * 1.5]]))
        ax.set_ylim(-0.05 * top, min(top * 1.05, 4 * 16 + 5))
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7, loc="upper center")
    if title:
        fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def write_profiles(profiles: dict, out) -> dict:
    """``profile.csv`` (name, theta, delta_chi2, converged) and ``profile.png`` in ``out``."""
    import csv
    from pathlib import Path

    out = Path(out)
    p = out / "profile.csv"
    with open(p, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["name", "theta", "delta_chi2", "converged"])
        for name, pr in profiles.items():
            for t, d, c in zip(pr["theta"], pr["delta_chi2"], pr["converged"]):
                w.writerow([name, f"{t:.10g}", f"{d:.6g}", bool(c)])
    return {"profile_csv": p, "profile_png": plot_profiles(profiles, out / "profile.png")}
