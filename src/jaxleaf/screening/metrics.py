"""The screen's metrics of a final tissue: the built-ins by name and user ``module:function``
metrics (imported from the screen file's folder), one row's worth of numbers per member."""

from __future__ import annotations

import importlib
import sys
from typing import Any

import numpy as np

#: Metrics computed from the final tissue by name (``chem_*`` give one column per chemical).
BUILTIN_METRICS = ("cells", "tissue_area", "convexity", "isoperimetric_ratio",
                   "mean_aspect_ratio", "chem_mean", "chem_max", "chem_spread")


def _user_metric(name: str, search_path: str = ""):
    mod, _, fn = name.partition(":")
    if not mod or not fn:
        raise ValueError(f"{name!r}: expected \"module:function\"")
    added = False
    if search_path and search_path not in sys.path:
        sys.path.insert(0, search_path)
        added = True
    try:
        m = importlib.import_module(mod)
    except ImportError as e:
        raise ValueError(f"{name!r}: cannot import module {mod!r} ({e})") from None
    finally:
        if added:
            sys.path.remove(search_path)
    f = getattr(m, fn, None)
    if not callable(f):
        raise ValueError(f"{name!r}: module {mod!r} has no function {fn!r}")
    return f


def tissue_metrics(tissue, names=BUILTIN_METRICS, user=(), search_path: str = "") -> dict:
    """The screen's metrics of a tissue: built-ins by name (see :data:`BUILTIN_METRICS`;
    ``chem_mean``/``chem_max``/``chem_spread`` give ``<chemical>_mean`` etc., spread = max - min
    over cells) and user functions ``"module:function"`` (tissue -> float or {name: float})."""
    from ..io.stats import stats

    s = stats(tissue)
    out: dict[str, Any] = {}
    for n in names:
        if n in ("chem_mean", "chem_max", "chem_spread"):
            c = np.asarray(tissue.chem)
            for i, cn in enumerate(tissue.chem_names):
                col = c[:, i] if c.size else np.zeros(0)
                f = {"chem_mean": np.mean, "chem_max": np.max,
                     "chem_spread": lambda x: np.max(x) - np.min(x)}[n]
                v = f(col) if col.size else np.nan
                out[f"{cn}_{n[5:]}"] = float(v)
        else:
            out[n] = s.get(n, float("nan"))
    for u in user:
        f = _user_metric(u, search_path)
        v = f(tissue)
        name = u.partition(":")[2]
        if isinstance(v, dict):
            out.update({str(k): _num(x) for k, x in v.items()})
        else:
            out[name] = _num(v)
    return out


def _num(x):
    try:
        return float(x)
    except (TypeError, ValueError):
        return str(x)


__all__ = ["BUILTIN_METRICS", "tissue_metrics"]
