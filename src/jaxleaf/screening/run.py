"""The screen driver, :func:`screen`: resume from the output directory, the batches run here one
after another or on Dask workers, a row stored as each member finishes, progress, then the table
and the plot."""

from __future__ import annotations

import dataclasses
import sys
import time
from pathlib import Path

from .batch import _run_batch_on_worker, run_batch, stopped_warning
from .plot import plot_results
from .spec import ScreenSpec, load_screen
from .store import ResultStore, write_table


class MemberProgress:
    """Members done / total with elapsed time and ETA: a bar on a terminal (and in a Jupyter
    notebook), lines otherwise."""

    def __init__(self, total: int, skipped: int = 0, stream=None, enabled: bool = True):
        self.total, self.skipped, self.done = total, skipped, skipped
        self.stream = stream if stream is not None else sys.stderr
        self.enabled = enabled
        from ..scene.runner import _notebook_stream  # a Jupyter cell redraws on "\r" too

        self.tty = enabled and ((hasattr(self.stream, "isatty") and self.stream.isatty())
                                or _notebook_stream(self.stream))
        self.t0 = time.perf_counter()
        self.bad = 0

    @staticmethod
    def _fmt(s: float) -> str:
        s = int(round(s))
        return f"{s // 3600}:{s // 60 % 60:02d}:{s % 60:02d}" if s >= 3600 else \
            f"{s // 60}:{s % 60:02d}"

    def update(self, row: dict) -> None:
        self.done += 1
        self.bad += row.get("status") != "ok"
        if not self.enabled:
            return
        el = time.perf_counter() - self.t0
        new = self.done - self.skipped
        eta = el / new * (self.total - self.done) if new else 0.0
        msg = (f"{self.done}/{self.total} members  {self.bad} not ok  {self._fmt(el)} elapsed  "
               f"ETA {self._fmt(eta)}")
        if self.tty:
            n = int(28 * self.done / max(self.total, 1))
            self.stream.write(f"\r[{'#' * n}{'.' * (28 - n)}] {msg}   ")
        else:
            self.stream.write(msg + "\n")
        self.stream.flush()

    def close(self) -> None:
        if self.enabled and self.tty:
            self.stream.write("\n")
            self.stream.flush()


# ----------------------------------------------------------------------------- the driver
@dataclasses.dataclass
class ScreenResult:
    """Outcome of :func:`screen`: ``rows`` (one dict per member, in member order), ``out``,
    ``table`` (paths), ``plot`` (path or None), ``ran`` / ``skipped`` member counts."""

    rows: list
    out: Path | None
    table: list
    plot: Path | None
    ran: int
    skipped: int
    spec: ScreenSpec


def screen(spec, out=None, scheduler=None, progress: bool = True, stream=None,
           plot: bool = True, pin: bool = True) -> ScreenResult:
    """Run a screen (a :class:`ScreenSpec` or a screen file path).

    Args:
        out: output directory (resumable; see :mod:`jaxleaf.screening.store`) or ``None``
            (nothing written, no resume).
        scheduler: ``None`` (batches one after another here), a Dask ``Client``, a scheduler
            address ``"tcp://host:8786"``, or ``"local:N"`` (a LocalCluster of N processes on
            127.0.0.1). Without ``screen.batch_size`` the members are split over the workers
            (:meth:`ScreenSpec.batch_size_for`; a given batch_size is kept). Dask workers need
            jaxleaf (and user metric modules) importable and, for snapshots, the output
            directory on a shared file system; rows come back to this process, which stores
            them.
        pin: with ``"local:N"`` and N at most the cores this process may use, pin worker ``k``
            to the ``k``-th of them (:func:`jaxleaf.screening.workers.pin_process`; measured
            faster on a CPU).
    """
    if not isinstance(spec, ScreenSpec):
        spec = load_screen(spec)
    members = spec.members()
    store = None
    done: dict = {}
    if out is not None:
        out = Path(out)
        store = ResultStore(out, spec)
        store.prepare()
        done = store.done(members)
    todo = [m for m in members if m.index not in done]
    bar = MemberProgress(len(members), skipped=len(done), stream=stream, enabled=progress)
    rows = dict(done)

    def on_row(row):
        rows[row["member"]] = row
        if store is not None:
            store.add(row)
        bar.update(row)

    client, cluster, n_workers = None, None, None
    if todo and scheduler is not None:  # (no scheduler: no Dask import, ~0.7-2 s)
        from .workers import _client_for, worker_count  # imports Dask

        client, cluster = _client_for(scheduler, pin)
        n_workers = worker_count(client) if client is not None else None
    # without a given batch_size, split the members over the workers (spec.batch_size_for)
    size = spec.batch_size_for(len(todo), n_workers)
    batches = spec.batches(todo, size)
    if progress and batches:  # the first rows come only after a batch compiled and ran
        (stream or sys.stderr).write(
            f"jaxleaf screen: {len(todo)} to run ({len(done)} done already) in {len(batches)} "
            f"batch(es) of up to {size}; a row is written as each member finishes "
            "(the first batch compiles first)\n")
        (stream or sys.stderr).flush()
    if cluster is not None and progress and 0 < len(batches) < len(cluster.workers):
        nw = len(cluster.workers)
        (stream or sys.stderr).write(
            f"jaxleaf screen: {len(batches)} batch(es) for {nw} workers, so some workers idle: "
            f"a batch_size of at most {-(-len(todo) // nw)} uses them all\n")
    try:
        if client is None:
            for b in batches:
                run_batch(spec, b, None if out is None else str(out), on_row)
        else:
            from dask.distributed import as_completed

            from ..precision import x64_enabled

            futs = [client.submit(_run_batch_on_worker, x64_enabled(), spec, b,
                                  None if out is None else str(out), pure=False)
                    for b in batches]
            for fut in as_completed(futs):
                for row in fut.result():
                    on_row(row)
    finally:
        bar.close()
        if cluster is not None:
            client.close()
            cluster.close()
    ordered = [rows[m.index] for m in members]
    warn = stopped_warning(ordered)
    if warn and progress:
        (stream or sys.stderr).write(f"jaxleaf screen: warning: {warn}\n")
    table, pl = [], None
    if out is not None:
        table_rows = [{k: v for k, v in r.items() if k != "wall_s"} for r in ordered]
        table = write_table(table_rows, out)
        if plot:
            pl = plot_results(ordered, spec, out / "plot.png")
    return ScreenResult(rows=ordered, out=out, table=table, plot=pl, ran=len(todo),
                        skipped=len(done), spec=spec)


__all__ = ["MemberProgress", "ScreenResult", "screen"]
