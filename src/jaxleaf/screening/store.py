"""The output directory of a screen (``screen(spec, out=DIR)``, ``jaxleaf screen --out DIR``)::

    DIR/screen.toml        the screen as given (a rerun must match it)
    DIR/members/NNNNNN.json  one result row per member, written atomically when it finishes
    DIR/results.csv        the table (also results.parquet when pyarrow is installed): member,
                           parameters, seed, status, stopped ("max_cells": at run.max_cells;
                           "steps": after run.steps; "failed"), steps, metrics; a warning is
                           printed when finished members stopped for different reasons
    DIR/plot.png           heatmap (two parameters) or lines (one parameter) of plot.metric
    DIR/snapshots/NNNNNN.npz final tissues (screen.snapshots)

Rerunning the same screen into the same DIR skips the members that have a row (resume).
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

from ..io.atomic import atomic_write, atomic_write_text
from .metrics import _num
from .spec import ScreenError, ScreenSpec


class ResultStore:
    """``DIR/members/NNNNNN.json``: one row per finished member (atomic writes)."""

    def __init__(self, out: Path, spec: ScreenSpec):
        self.out = Path(out)
        self.dir = self.out / "members"
        self.spec = spec

    def prepare(self) -> None:
        out = self.out
        if out.exists() and not out.is_dir():
            raise ScreenError(self.spec.path, "--out", f"{out} exists and is not a directory")
        if out.is_dir() and any(out.iterdir()) and not (out / "screen.toml").is_file():
            raise ScreenError(self.spec.path, "--out", f"{out} is a non-empty directory that is "
                              "not a jaxleaf screen; choose another --out")
        text = Path(self.spec.path).read_text()
        if self.spec.cli_sets:  # part of what the results are of (comments: still a screen)
            sets = dict(self.spec.sets)
            text += "\n# jaxleaf screen --set (command line):\n" + "".join(
                f"#   {k}={sets[k]!r}\n" for k in self.spec.cli_sets)
        if (out / "screen.toml").is_file() and (out / "screen.toml").read_text() != text:
            raise ScreenError(self.spec.path, "--out", f"{out} holds results of a different "
                              "screen (file or --set); choose another --out (or delete it)")
        self.dir.mkdir(parents=True, exist_ok=True)
        atomic_write_text(out / "screen.toml", text)

    def done(self, members: list) -> dict:
        """Rows already stored for ``members`` (checked against their parameters and seed)."""
        rows = {}
        for m in members:
            p = self.dir / f"{m.index:06d}.json"
            if not p.is_file():
                continue
            try:
                row = json.loads(p.read_text())
            except (OSError, ValueError):
                continue  # a damaged row is rerun
            same = row.get("seed") == m.seed and all(
                _same(row.get(k), v) for k, v in m.params)
            if not same:
                raise ScreenError(self.spec.path, "--out", f"{p} does not match member "
                                  f"{m.index} of this screen; choose another --out")
            rows[m.index] = row
        return rows

    def add(self, row: dict) -> None:
        atomic_write_text(self.dir / f"{row['member']:06d}.json", json.dumps(row, default=_num))


def _same(a, b) -> bool:
    if isinstance(b, float) and isinstance(a, (int, float)):
        return math.isclose(a, b, rel_tol=1e-12, abs_tol=0.0) or a == b
    return a == b


def write_table(rows: list, out: Path) -> list:
    """``results.csv`` (+ ``results.parquet`` with pyarrow); returns the paths written."""
    cols = list(dict.fromkeys(k for r in rows for k in r))
    def write_csv(f):
        w = csv.DictWriter(f, cols)
        w.writeheader()
        for r in rows:
            w.writerow({k: r.get(k, "") for k in cols})

    paths = [atomic_write(out / "results.csv", write_csv)]
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:
        return paths
    table = pa.table({k: [r.get(k) for r in rows] for k in cols})  # missing metrics: null
    atomic_write(out / "results.parquet", lambda f: pq.write_table(table, f), binary=True)
    paths.append(out / "results.parquet")
    return paths


__all__ = ["ResultStore", "write_table"]
