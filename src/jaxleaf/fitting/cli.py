"""``jaxleaf fit FIT.toml --out DIR``: fit model rates to data from a fit file (its format:
:mod:`jaxleaf.fitting.config`).

Outputs in DIR: ``params.csv``, ``correlation.csv``, ``loss.csv``, ``loss.png``,
``predictions.csv``, ``predicted_vs_observed.png``, ``summary.txt``, ``fit.toml`` (the input),
``profile.csv`` and ``profile.png`` (with ``profile``).
Errors print ``jaxleaf: error: FILE: KEY: message`` and return 2; a fit that did not converge
(stopped "max_steps" or "stalled": the summary says so in a WARNING line) or whose solve failed
returns 1, its outputs written.
"""

from __future__ import annotations

import argparse
import shutil
import sys
from pathlib import Path

from .config import FitConfig, _setting, _shape_inputs, load_fit, prepare
from .errors import FitError
from .optimise import fit, fit_batch
from .report import FitResult, best_of
from .shape import fit_shape


def run_fit(cfg: FitConfig, progress: bool = True, stream=None) -> FitResult | list:
    """Run the fit of a loaded fit file; returns the :class:`FitResult` (the best of a
    multi-start, the others in ``result.members``)."""
    f = cfg.fit
    if _setting(cfg) == "shape":
        return _run_shape(cfg, progress, stream)
    model, source, chem = prepare(cfg, progress)
    kw = dict(bounds=f.get("bounds"), start=f.get("start"), loss=f["loss"],
              optimizer=f["optimizer"], gtol=f["gtol"], xtol=f["xtol"],
              profile=f["profile"], profile_points=f["profile_points"],
              learning_rate=f["learning_rate"],
              schedule=f["schedule"], steps=f["steps"], warmup_steps=f["warmup_steps"],
              end_fraction=f["end_fraction"], clip=f["clip"] or None, tol=f["tol"],
              patience=f["patience"], loss_tol=f["loss_tol"] or None, adjoint=f["adjoint"],
              chemistry=chem, uncertainty=f["uncertainty"], huber_delta=f["huber_delta"],
              progress=progress, stream=stream)
    try:
        if f["starts"] > 1:
            res = fit_batch(model, source, cfg.data_file, f["params"], n_starts=f["starts"],
                            spread=f["spread"], seed=f["seed"], **kw)
            return best_of(res)
        return fit(model, source, cfg.data_file, f["params"], **kw)
    except FitError as e:
        raise e.located(cfg.path) from None


def _run_shape(cfg: FitConfig, progress: bool, stream):
    f = cfg.fit
    tissue, mech, ham = _shape_inputs(cfg)
    try:
        res = fit_shape(tissue, cfg.data_file, f["params"], f.get("bounds"), mech=mech, ham=ham,
                        loss=f["loss"], start=f.get("start"), n_starts=f["starts"],
                        spread=f["spread"], seed=f["seed"], optimizer=f["optimizer"],
                        gtol=f["gtol"], xtol=f["xtol"], profile=f["profile"],
                        profile_points=f["profile_points"], learning_rate=f["learning_rate"],
                        schedule=f["schedule"], steps=f["steps"],
                        warmup_steps=f["warmup_steps"], end_fraction=f["end_fraction"],
                        clip=f["clip"] or None, tol=f["tol"], patience=f["patience"],
                        loss_tol=f["loss_tol"] or None, uncertainty=f["uncertainty"],
                        progress=progress, stream=stream)
    except FitError as e:
        raise e.located(cfg.path) from None
    return best_of(res) if len(res) > 1 else res[0]


def _err(msg: str, code: int = 2) -> int:
    sys.stderr.write(f"jaxleaf: error: {msg}\n")
    sys.stderr.flush()
    return code


def main(argv=None) -> int:
    """``jaxleaf fit FIT.toml [--out DIR] [--set section.key=value] [--quiet]``."""
    from ..precision import enable_x64

    enable_x64()  # a command runs in float64, as every scene's default dtype needs
    ap = argparse.ArgumentParser(prog="jaxleaf fit",
                                 description="Fit model parameters to measured concentrations.")
    ap.add_argument("fitfile", help="fit file (configs/fit_*.toml)")
    ap.add_argument("--out", help="output directory (default runs/<fit file name>)")
    ap.add_argument("--set", dest="sets", action="append", default=[],
                    metavar="SECTION.KEY=VALUE", help="override a key (value parsed as TOML)")
    ap.add_argument("--quiet", "-q", action="store_true", help="no progress output")
    try:
        a = ap.parse_args(list(sys.argv[1:] if argv is None else argv))
    except SystemExit as e:
        return int(e.code or 0)
    try:
        cfg = load_fit(a.fitfile, a.sets)
    except FitError as e:
        return _err(str(e))
    from ..cli.main import enable_compilation_cache

    enable_compilation_cache()
    out = Path(a.out) if a.out else Path("runs") / Path(a.fitfile).stem
    if out.exists() and not out.is_dir():
        return _err(f"{out}: exists and is not a directory")
    try:
        res = run_fit(cfg, progress=not a.quiet)
    except FitError as e:
        return _err(str(cfg.blame(e)))
    except (RuntimeError, ValueError) as e:  # SimulationError/ChemistryError in the growth run
        return _err(f"{cfg.path}: fit failed: {str(e).splitlines()[0]}", 1)
    except KeyboardInterrupt:  # before the solver's first iteration (compiling, recording)
        sys.stdout.flush()
        sys.stderr.write("jaxleaf: interrupted before the first fit iteration: nothing saved\n")
        sys.stderr.flush()
        return 130
    out.mkdir(parents=True, exist_ok=True)
    paths = res.write(out)
    shutil.copyfile(cfg.path, out / "fit.toml")
    print(res.summary())
    shown = [k for k in ("params", "loss_png", "predicted_png", "profile_png") if k in paths]
    width = max(len("output:"), *(len(k) + 1 for k in shown)) + 1
    print(f"{'output:':{width}s}{out}")
    for k in shown:
        print(f"{k + ':':{width}s}{paths[k]}")
    if res.interrupted:
        what = ("the best parameters so far (params.csv, not converged), the loss trace "
                "(loss.csv) and the predictions" if res.stopped == "interrupted" else
                "the converged fit without its profiles")
        sys.stdout.flush()
        sys.stderr.write(f"jaxleaf: interrupted: saved {what} in {out}\n")
        sys.stderr.flush()
        return 130
    return 0 if res.ok else 1
