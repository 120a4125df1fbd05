"""Target data of a fit: reading, checking and writing data files, and matching them to the
prediction grid (:class:`Targets`).

Target data (:func:`read_data`): CSV with columns ``time, cell, chemical, value`` (or ``x, y``
instead of ``cell``: matched to the nearest cell centroid, e.g. from a segmented image; optional
``sigma`` per row), or ``.npz`` with the same columns or a dense ``values (T, C, n)`` with
``times``; missing values (NaN, or absent rows) are masked out of the loss.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Callable
from pathlib import Path
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from ..tissue.tissue import Tissue, polygon_moments
from .errors import FitError

DATA_COLUMNS = ("time", "cell", "x", "y", "chemical", "value", "sigma")


def read_data(source) -> dict:
    """Target data as columns ``{name: (rows,) array}``.

    ``source``: a CSV path (header ``time, cell, chemical, value`` or ``time, x, y, chemical,
    value``, optional ``sigma``; empty or ``nan`` values are missing), a ``.npz`` path (the same
    columns as arrays, or dense ``values (T, C, n)`` + ``times (T,)`` + optional ``chemicals``), or
    a dict of the columns. Raises :class:`FitError` naming the file and row.
    """
    if isinstance(source, dict):
        cols = {k: np.asarray(v) for k, v in source.items()}
        return _check_columns(cols, "<data>")
    p = Path(source)
    if not p.is_file():
        raise FitError(f"no such data file: {p}", "data.file")
    if p.suffix.lower() == ".npz":
        try:
            with np.load(p, allow_pickle=False) as z:
                raw = {k: z[k] for k in z.files}
        except (OSError, ValueError) as e:
            raise FitError(f"{p}: cannot read .npz: {e}", "data.file") from None
        if "values" in raw:
            raw = _dense_to_columns(raw, p)
        return _check_columns(raw, p)
    cols = read_csv_columns(p, DATA_COLUMNS, "chemical", "time, cell, chemical, value")
    out = {h: np.asarray(v, object if h == "chemical" else float) for h, v in cols.items()}
    return _check_columns(out, p)


def read_csv_columns(p, allowed, text_column: str, header: str) -> dict:
    """Columns of the CSV data file ``p`` (``#`` lines skipped) as lists: ``text_column`` as
    strings, the others as floats (empty: NaN). Every problem is one :class:`FitError` line
    naming the file (and line and column); ``header`` is the header the message suggests."""
    try:
        with open(p, newline="") as f:
            rows = [r for r in csv.reader(f) if r and not r[0].lstrip().startswith("#")]
    except (OSError, UnicodeDecodeError) as e:
        raise FitError(f"{p}: cannot read: {e}", "data.file") from None
    if not rows:
        raise FitError(f"{p}: empty data file (expected a header '{header}')", "data.file")
    head = [h.strip().lower() for h in rows[0]]
    unknown = [h for h in head if h not in allowed]
    if unknown:
        raise FitError(f"{p}: unknown column {unknown[0]!r}; allowed: {', '.join(allowed)}",
                       "data.file")
    cols: dict[str, list] = {h: [] for h in head}
    for i, r in enumerate(rows[1:], start=2):
        if len(r) != len(head):
            raise FitError(f"{p}: line {i}: {len(r)} fields, the header has {len(head)}",
                           "data.file")
        for h, v in zip(head, r):
            v = v.strip()
            if h == text_column:
                cols[h].append(v)
                continue
            try:
                cols[h].append(float(v) if v else math.nan)
            except ValueError:
                raise FitError(f"{p}: line {i}: column {h!r}: {v!r} is not a number",
                               "data.file") from None
    return cols


def _dense_to_columns(raw, p) -> dict:
    vals = np.asarray(raw["values"], float)
    if vals.ndim != 3 or "times" not in raw:
        raise FitError(f"{p}: dense data needs values (T, C, n) and times (T,)", "data.file")
    T, C, n = vals.shape
    names = list(raw["chemicals"]) if "chemicals" in raw else list(range(n))
    ti, ci, ki = np.meshgrid(np.arange(T), np.arange(C), np.arange(n), indexing="ij")
    return {"time": np.asarray(raw["times"], float)[ti.ravel()], "cell": ci.ravel().astype(float),
            "chemical": np.asarray([names[k] for k in ki.ravel()], object),
            "value": vals.ravel()}


def _check_columns(cols: dict, p) -> dict:
    unknown = [k for k in cols if k not in DATA_COLUMNS]
    if unknown:
        raise FitError(f"{p}: unknown column {unknown[0]!r}; allowed: {', '.join(DATA_COLUMNS)}",
                       "data.file")
    for need in ("time", "chemical", "value"):
        if need not in cols:
            raise FitError(f"{p}: missing column {need!r} (need time, cell or x/y, chemical, "
                           "value)", "data.file")
    has_cell, has_xy = "cell" in cols, ("x" in cols and "y" in cols)
    if has_cell == has_xy:
        raise FitError(f"{p}: give either a 'cell' column or 'x' and 'y' columns", "data.file")
    n = len(cols["value"])
    if any(len(v) != n for v in cols.values()):
        raise FitError(f"{p}: columns of different lengths", "data.file")
    if n == 0:
        raise FitError(f"{p}: empty data (no rows)", "data.file")
    out = {k: (np.asarray(v, object) if k == "chemical" else np.asarray(v, float))
           for k, v in cols.items()}
    for k in ("time",) + (("cell",) if has_cell else ("x", "y")):
        bad = ~np.isfinite(out[k])
        if bad.any():
            i = int(np.argmax(bad))
            raise FitError(f"{p}: row {i + 1}: {k} is missing or not finite", "data.file")
    if has_cell:
        c = out["cell"]
        if np.any(c != np.round(c)) or np.any(c < 0):
            i = int(np.argmax((c != np.round(c)) | (c < 0)))
            raise FitError(f"{p}: row {i + 1}: cell {c[i]:g} is not a cell index (>= 0 integer)",
                           "data.file")
    if "sigma" in out:
        s = out["sigma"]
        bad = np.isfinite(out["value"]) & ~(np.isfinite(s) & (s > 0))
        if bad.any():
            i = int(np.argmax(bad))
            raise FitError(f"{p}: row {i + 1}: sigma must be > 0", "data.file")
    if not np.isfinite(out["value"]).any():
        raise FitError(f"{p}: no observations (every value is missing)", "data.file")
    out["_file"] = str(p)
    return out


class Targets(NamedTuple):
    """Dense targets over the prediction grid: ``obs``, ``mask``, ``weight`` ``(T, C, n)`` (the
    forward model's ``T`` saved times) and the observation rows ``(t, cell, chem)`` for reports."""

    obs: np.ndarray
    mask: np.ndarray
    weight: np.ndarray
    rows: np.ndarray  # (n_obs, 3) int
    times: np.ndarray  # (T,) the prediction times
    sigma_given: bool = False  # the data had a sigma column (weights are 1 / sigma)


def _chem_index(chem_names, v, row, p) -> int:
    if isinstance(v, (int, np.integer)) or (isinstance(v, float) and v == int(v)):
        k = int(v)
    elif isinstance(v, str) and v.strip().lstrip("-").isdigit():
        k = int(v)
    else:
        v = str(v).strip()
        if v not in chem_names:
            raise FitError(f"{p}: row {row + 1}: unknown chemical {v!r}; the model has "
                           f"{', '.join(chem_names)}", "data")
        return chem_names.index(v)
    if not 0 <= k < len(chem_names):
        raise FitError(f"{p}: row {row + 1}: chemical index {k} out of range (the model has "
                       f"{len(chem_names)}: {', '.join(chem_names)})", "data")
    return k


def centroids(t: Tissue) -> np.ndarray:
    """``(C, 2)`` area centroids of the cells of a host tissue."""
    return np.array([polygon_moments(t.pos[r])[1] for r in t.cells], float)


def build_targets(cols: dict, chem_names, times: np.ndarray, n_cells, capacity: int,
                  cell_centres: Callable[[int], np.ndarray] | None = None,
                  time_tol: float = 1e-6) -> Targets:
    """Match data columns to the prediction grid ``times (T,)``: each row's time must be one of
    ``times`` (relative tolerance ``time_tol``), its cell exist at that time (``n_cells[t]``), or
    its position ``x, y`` lie within the tissue (nearest centroid, ``cell_centres(t) (C_t, 2)``).
    Duplicate ``(time, cell, chemical)`` rows are averaged (weight ``sqrt(count) / sigma``)."""
    p = cols.get("_file", "<data>")
    times = np.asarray(times, float)
    T, n = len(times), len(chem_names)
    tt = np.asarray(cols["time"], float)
    scale = max(1.0, float(np.max(np.abs(times))) if T else 1.0)
    dist = np.abs(tt[:, None] - times[None, :])
    ti = np.argmin(dist, axis=1)
    bad = dist[np.arange(len(tt)), ti] > time_tol * scale
    if bad.any():
        i = int(np.argmax(bad))
        shown = ", ".join(f"{x:g}" for x in times[:12]) + (" ..." if T > 12 else "")
        raise FitError(f"{p}: row {i + 1}: time {tt[i]:g} is not a time the model is saved at "
                       f"({shown})", "data")
    value = np.asarray(cols["value"], float)
    sigma = np.asarray(cols.get("sigma", np.ones_like(value)), float)
    keep = np.isfinite(value)
    if "cell" in cols:
        cell = np.asarray(cols["cell"], float).astype(int)
        for i in np.nonzero(keep)[0]:
            if cell[i] >= n_cells[ti[i]]:
                raise FitError(f"{p}: row {i + 1}: cell {cell[i]} does not exist at time "
                               f"{tt[i]:g} (the tissue has {n_cells[ti[i]]} cells, 0.."
                               f"{n_cells[ti[i]] - 1})", "data")
    else:
        xy = np.stack([cols["x"], cols["y"]], axis=1)
        cell = np.zeros(len(tt), int)
        for k in np.unique(ti[keep]):
            cen = cell_centres(int(k))
            sel = np.nonzero(keep & (ti == k))[0]
            d = np.linalg.norm(xy[sel, None, :] - cen[None], axis=2)
            j = np.argmin(d, axis=1)
            spacing = np.sqrt(np.mean(np.sum((cen - cen.mean(0)) ** 2, 1)) / max(len(cen), 1)) \
                * 4 if len(cen) > 1 else np.inf
            far = d[np.arange(len(sel)), j] > max(spacing, 1e-12)
            if far.any():
                i = int(sel[np.argmax(far)])
                raise FitError(f"{p}: row {i + 1}: position ({xy[i, 0]:g}, {xy[i, 1]:g}) is not "
                               "near any cell of the tissue", "data")
            cell[sel] = j
    chem = np.array([_chem_index(list(chem_names), v, i, p) if keep[i] else 0
                     for i, v in enumerate(cols["chemical"])], int)
    if not keep.any():
        raise FitError(f"{p}: no observations (every value is missing)", "data")
    obs = np.zeros((T, capacity, n))
    cnt = np.zeros((T, capacity, n))
    ivar = np.zeros((T, capacity, n))
    idx = (ti[keep], cell[keep], chem[keep])
    np.add.at(obs, idx, value[keep])
    np.add.at(cnt, idx, 1.0)
    np.add.at(ivar, idx, 1.0 / sigma[keep] ** 2)
    mask = cnt > 0
    obs = np.where(mask, obs / np.maximum(cnt, 1), 0.0)
    # Mean of k rows with variances s_i^2 has variance sum(s_i^2) / k^2 ~ 1 / sum(1 / s_i^2)
    # for equal s_i; weight = 1 / (its standard deviation).
    weight = np.where(mask, np.sqrt(ivar), 0.0)
    rows = np.argwhere(mask)
    return Targets(obs=obs, mask=mask, weight=weight, rows=rows, times=times,
                   sigma_given="sigma" in cols)


def loss_weights(tg: Targets, loss: str) -> Targets:
    """Targets with the weights the loss needs: ``1 / sigma`` on concentrations; for
    ``log_mse`` with a sigma column ``value / sigma`` (the standard deviation of a log
    concentration is ``sigma / value``)."""
    if loss == "log_mse" and tg.sigma_given:
        return tg._replace(weight=tg.weight * np.abs(tg.obs))
    return tg


def _device_targets(tg: Targets):
    return (jnp.asarray(tg.obs), jnp.asarray(tg.mask), jnp.asarray(tg.weight))


def write_columns_csv(cols: dict, path, keys, text_column: str) -> Path:
    """Write the columns ``keys`` of ``cols`` as a CSV (atomically: a temporary file renamed over
    ``path``): ``text_column`` as text, ``cell`` as integers, other values ``%.12g`` (empty for
    a non-finite one)."""
    from ..io.atomic import atomic_write

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)

    def cell(k, v):
        if k == text_column:
            return str(v)
        if k == "cell":
            return str(int(v))
        return "" if not np.isfinite(v) else f"{float(v):.12g}"

    def write(f):
        w = csv.writer(f)
        w.writerow(keys)
        for i in range(len(cols["value"])):
            w.writerow([cell(k, cols[k][i]) for k in keys])

    return atomic_write(path, write)


def write_data_csv(cols: dict, path) -> Path:
    """Write data columns as a CSV (``time, cell|x,y, chemical, value[, sigma]``)."""
    return write_columns_csv(cols, path, [k for k in DATA_COLUMNS if k in cols], "chemical")
