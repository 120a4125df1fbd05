"""What a fit reports: :class:`FitResult` (summary, warnings), :func:`best_of` a multi-start, the
result files and plots (:func:`write_outputs`) and the progress bar.
"""

from __future__ import annotations

import csv
import dataclasses
import math
import sys
import time as _time
from pathlib import Path

import numpy as np

from ..models._base import AbstractModel
from .profile import write_profiles
from .solve import Convergence
from .uncertainty import Uncertainty


@dataclasses.dataclass
class FitResult:
    """Outcome of :func:`fit`.

    Attributes:
        names: fitted parameter names; values / start: ``(P,)`` fitted and starting values;
        params: ``{name: value}``; model: the model with the fitted values;
        loss: the loss at ``values``; losses: ``(iterations,)`` loss after each iteration;
        lrs: learning rates (optax solvers; NaN otherwise); steps: iterations run;
        stopped: "converged" | "max_steps" | "stalled" (:class:`Convergence`); convergence: the
        test's numbers and thresholds; solver: "lm" | "bfgs" | optax's name;
        skipped: updates skipped (non-finite loss, optax); ok: converged and the final solve
        succeeded; u: transformed values;
        observed / predicted: ``(n_obs,)`` at the data points, rows ``(n_obs, 3)`` (time index,
        cell, chemical) with times and chem_names; loss_name: the loss;
        uncertainty: :class:`Uncertainty` or None; profiles: :func:`profile` results or None;
        wall_s: seconds; members / n_at_best: all members of a multi-start and how many reached
        the best optimum (:func:`best_of`).
    """

    names: tuple
    values: np.ndarray
    start: np.ndarray
    model: AbstractModel
    loss: float
    losses: np.ndarray
    lrs: np.ndarray
    steps: int
    stopped: str
    skipped: int
    ok: bool
    u: np.ndarray
    specs: tuple
    observed: np.ndarray
    predicted: np.ndarray
    rows: np.ndarray
    times: np.ndarray
    chem_names: tuple
    uncertainty: Uncertainty | None = None
    wall_s: float = 0.0
    members: list | None = None  # all members of a multi-start run (fit_batch via the CLI)
    convergence: Convergence | None = None
    solver: str = "lm"
    loss_name: str = "mse"
    n_at_best: int | None = None
    profiles: dict | None = None
    quantity: str = "chemical"  # what the data columns are ("observable" for shape fits)
    interrupted: bool = False  # Ctrl-C stopped the fit or its profiles
    problem: object = dataclasses.field(default=None, repr=False)  # for profile()
    targets: object = dataclasses.field(default=None, repr=False)  # (device, host) targets

    @property
    def params(self) -> dict:
        return dict(zip(self.names, map(float, self.values)))

    @property
    def stderr(self) -> dict:
        if self.uncertainty is None:
            return {}
        return dict(zip(self.names, map(float, self.uncertainty.stderr)))

    @property
    def converged(self) -> bool:
        return self.stopped == "converged"

    def warnings(self) -> list:
        """One line per thing a reader must know: not converged, unreliable errors, a chi-square
        that does not match sigma, a failed final solve."""
        out = []
        if not self.converged:
            c = self.convergence
            out.append(f"WARNING: the fit did not converge (stopped: {self.stopped}"
                       + (f"; {c.describe()}" if c is not None else "") +
                       "): the values are not an optimum; raise fit.steps, try other starts, "
                       "or optimizer = \"lm\"")
        elif not self.ok:
            out.append("WARNING: the chemistry solve failed at the result")
        if self.interrupted:
            out.append("WARNING: interrupted (Ctrl-C): " + (
                "the values are the best point reached so far" if self.stopped == "interrupted"
                else "the profiles were not finished and are left out"))
        unc = self.uncertainty
        if unc is not None and not unc.reliable:
            out.append("WARNING: standard errors are UNRELIABLE (computed at a point that is not "
                       "a converged optimum)")
        if unc is not None and unc.chi2_check():
            out.append(f"WARNING: chi-square per degree of freedom {unc.chi2_per_dof:.3g} is "
                       f"{unc.chi2_check()}")
        for name, pr in (self.profiles or {}).items():
            if not all(math.isfinite(x) for x in pr["interval"]):
                out.append(f"WARNING: the profile of {name} does not reach the 95 % level on "
                           "one side or both within its grid: the data do not bound it there "
                           "(its Gauss-Newton interval is not to be trusted; see profile.png)")
        return out

    def noise_line(self) -> str:
        unc = self.uncertainty
        if unc is None:
            return ""
        if unc.sigma_given:
            return (f"  noise: sigma from the data; chi-square {unc.chi2:.4g} for {unc.dof} "
                    f"degrees of freedom (chi2/dof {unc.chi2_per_dof:.3g}; ~1 when sigma is "
                    "right)")
        if self.loss_name == "log_mse":
            sd = math.sqrt(unc.residual_variance)
            return (f"  noise: no sigma column; assumed equal in log (relative noise) for every "
                    f"observation, estimated from the residuals: s = {sd:.3g} in log")
        return (f"  noise: no sigma column; assumed equal (absolute) for every observation, "
                f"estimated from the residuals: s = {math.sqrt(unc.residual_variance):.3g}. "
                "For multiplicative (relative) noise use loss = \"log_mse\"")

    def summary(self) -> str:
        c = self.convergence
        lines = [f"fit: loss {self.loss:.6g} ({self.loss_name}) after {self.steps} iterations of "
                 f"{self.solver} (stopped: {self.stopped}"
                 f"{f', {self.skipped} skipped' if self.skipped else ''})"]
        if c is not None:
            lines.append(f"  convergence: {c.describe()}")
            if c.at_bound:
                lines.append(f"  at a bound (the gradient pushes outwards; left out of the test): "
                             f"{', '.join(c.at_bound)}")
        if self.members and len(self.members) > 1:
            nc = sum(m.converged for m in self.members)
            lines.append(f"  multi-start: {len(self.members)} starts, {nc} converged, "
                         f"{self.n_at_best} reached the best optimum (loss within "
                         f"{BEST_RTOL:g} relative, or values within {BEST_UTOL:g} in log)")
        unc = self.uncertainty
        for i, n in enumerate(self.names):
            s = f"  {n:24s} {self.values[i]:.6g}  (start {self.start[i]:.4g})"
            if unc is not None:
                se = unc.stderr[i]
                rel = se / abs(self.values[i]) if self.values[i] else math.inf
                s += f"  +- {se:.3g} ({100 * rel:.2g} %)"
                if not unc.reliable:
                    s += "  UNRELIABLE (not converged)"
                elif not unc.identifiable[i]:
                    s += "  NOT IDENTIFIABLE from these data"
            if self.profiles and n in self.profiles:
                lo, hi = (f"{x:.4g}" if math.isfinite(x) else "open"
                          for x in self.profiles[n]["interval"])
                s += f"  profile 95 %: [{lo}, {hi}]"
            lines.append(s)
        if unc is not None and len(self.names) > 1:
            P = len(self.names)
            worst = max(((abs(unc.correlation[i, j]), i, j) for i in range(P)
                         for j in range(i + 1, P)), default=(0, 0, 0))
            lines.append(f"  largest correlation {self.names[worst[1]]} ~ "
                         f"{self.names[worst[2]]}: {unc.correlation[worst[1], worst[2]]:+.3f}; "
                         f"condition of J^T J {unc.condition:.3g}")
        if unc is not None:
            lines.append(self.noise_line())
        lines += self.warnings()
        return "\n".join(lines)

    def write(self, out) -> dict:
        """Write ``params.csv``, ``correlation.csv``, ``loss.csv``, ``predictions.csv``,
        ``loss.png``, ``predicted_vs_observed.png``, ``summary.txt`` (and ``profile.csv``,
        ``profile.png`` with profiles) to ``out``; returns ``{name: path}``."""
        return write_outputs(self, out)


BEST_RTOL = 1e-6  # members within this relative loss of the best reached the best optimum,
BEST_UTOL = 1e-4  # or within this of its values in the fitted (log) space (exact data: loss ~ 0)


def best_of(results: list) -> FitResult:
    """The best member of a multi-start (converged first, then the lowest loss), with
    ``members`` and ``n_at_best`` (converged members whose loss is within ``BEST_RTOL`` relative
    of the best, or whose fitted values are within ``BEST_UTOL`` of its in the transformed
    space) set."""
    def key(r):
        return (not r.converged, r.loss if math.isfinite(r.loss) else math.inf)

    best = min(results, key=key)
    tol = BEST_RTOL * abs(best.loss) + 1e-300
    best.n_at_best = sum(1 for r in results if r.converged and math.isfinite(r.loss) and (
        abs(r.loss - best.loss) <= tol or np.max(np.abs(r.u - best.u)) <= BEST_UTOL))
    best.members = results
    return best


class _Bar:
    """A hand-written progress bar on stderr (a line every 10 % when not a terminal)."""

    def __init__(self, total, stream=None, enabled=True, width=24, label="fit"):
        self.total, self.width, self.label = max(int(total), 1), width, label
        self.stream = stream if stream is not None else sys.stderr
        self.enabled = enabled
        self.tty = enabled and hasattr(self.stream, "isatty") and self.stream.isatty()
        self.every = max(1, self.total // 10)
        self.t0 = _time.perf_counter()

    def update(self, k, loss, best):
        if not self.enabled:
            return
        el = _time.perf_counter() - self.t0
        if self.tty:
            n = int(self.width * k / self.total)
            self.stream.write(f"\r{self.label} [{'#' * n}{'.' * (self.width - n)}] {k}/"
                              f"{self.total}  loss {loss:.4e}  best {best:.4e}  {el:.0f}s  ")
            self.stream.flush()
        elif k == 1 or k % self.every == 0:
            self.stream.write(f"{self.label} step {k}/{self.total} loss {loss:.4e} best "
                              f"{best:.4e} {el:.1f}s\n")
            self.stream.flush()

    def close(self):
        if self.enabled and self.tty:
            self.stream.write("\n")
            self.stream.flush()


def write_outputs(res: FitResult, out) -> dict:
    """Write the result files (see :meth:`FitResult.write`)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    paths = {}
    unc = res.uncertainty
    p = out / "params.csv"
    with open(p, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["name", "start", "value", "stderr", "rel_stderr", "identifiable",
                    "reliable", "transform", "lo", "hi", "profile_lo", "profile_hi"])
        for i, s in enumerate(res.specs):
            se = float(unc.stderr[i]) if unc is not None else math.nan
            rel = se / abs(res.values[i]) if res.values[i] else math.nan
            pr = (res.profiles or {}).get(s.name)
            plo, phi = pr["interval"] if pr else (math.nan, math.nan)
            w.writerow([s.name, f"{res.start[i]:.10g}", f"{res.values[i]:.10g}", f"{se:.6g}",
                        f"{rel:.6g}", "" if unc is None else bool(unc.identifiable[i]),
                        "" if unc is None else bool(unc.reliable), s.transform, s.lo, s.hi,
                        f"{plo:.10g}", f"{phi:.10g}"])
    paths["params"] = p
    if unc is not None:
        p = out / "correlation.csv"
        with open(p, "w", newline="") as f:
            w = csv.writer(f)
            w.writerow([""] + list(res.names))
            for i, n in enumerate(res.names):
                w.writerow([n] + [f"{x:.6f}" for x in unc.correlation[i]])
        paths["correlation"] = p
    p = out / "loss.csv"
    with open(p, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["iteration", "loss", "learning_rate"])
        for i, v in enumerate(res.losses):
            lr = res.lrs[i] if i < len(res.lrs) else math.nan
            w.writerow([i, f"{v:.10g}", f"{lr:.6g}"])
    paths["loss_csv"] = p
    p = out / "predictions.csv"
    with open(p, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["time", "cell", res.quantity, "observed", "predicted"])
        for (ti, c, k), o, q in zip(res.rows, res.observed, res.predicted):
            w.writerow([f"{res.times[ti]:.10g}", int(c), res.chem_names[k], f"{o:.10g}",
                        f"{q:.10g}"])
    paths["predictions"] = p
    p = out / "summary.txt"
    caveat = ("Standard errors: Gauss-Newton curvature of the loss at the optimum (local, "
              "linearised; assumes independent Gaussian noise of equal variance, or the given "
              "sigma, a model that fits, and identifiable parameters; correlated parameters give "
              "large errors, see correlation.csv). They are reliable only for a converged fit. "
              "Profile intervals (profile.png) do not assume the loss is quadratic.")
    p.write_text(res.summary() + "\n\n" + caveat + "\n")
    paths["summary"] = p
    paths.update(_plots(res, out))
    if res.profiles:
        paths.update(write_profiles(res.profiles, out))
    return paths


def _plots(res: FitResult, out: Path) -> dict:
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    paths = {}
    fig, ax = plt.subplots(figsize=(5, 3.5), dpi=100)
    steps = np.arange(len(res.losses))
    fin = np.isfinite(res.losses) & (res.losses > 0)
    ax.semilogy(steps[fin], res.losses[fin], lw=1.2)
    ax.set_xlabel(f"iteration ({res.solver})")
    ax.set_ylabel("loss")
    ax.set_title("fit loss")
    ax.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    p = out / "loss.png"
    fig.savefig(p)
    plt.close(fig)
    paths["loss_png"] = p
    fig, ax = plt.subplots(figsize=(4.5, 4.5), dpi=100)
    for k, name in enumerate(res.chem_names):
        sel = res.rows[:, 2] == k
        if sel.any():
            ax.scatter(res.observed[sel], res.predicted[sel], s=10, alpha=0.7, label=name)
    lo = float(np.nanmin(np.concatenate([res.observed, res.predicted])))
    hi = float(np.nanmax(np.concatenate([res.observed, res.predicted])))
    ax.plot([lo, hi], [lo, hi], "k--", lw=0.8)
    ax.set_xlabel("observed")
    ax.set_ylabel("predicted")
    ax.set_title("predicted vs observed")
    ax.legend(fontsize=8)
    fig.tight_layout()
    p = out / "predicted_vs_observed.png"
    fig.savefig(p)
    plt.close(fig)
    paths["predicted_png"] = p
    return paths
