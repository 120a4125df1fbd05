"""The run loop shared by :func:`jaxleaf.scene.runner.run` and :func:`~jaxleaf.scene.runner.resume`
(:func:`_drive`): step the simulation to the end (or ``max_cells``), one device program per frame
interval (one step at a time with chemistry), record summary rows, write a checkpoint at every
frame and, whatever stops the run (the end, Ctrl-C, a failed chemistry solve), of the last
complete step; then render. Its outcome is a :class:`Result`.
"""

from __future__ import annotations

import dataclasses
import math
import signal
import sys
import threading
import time
from pathlib import Path

import numpy as np

from ..errors import RenderInterrupted as RenderInterrupted
from .checkpoint import checkpoint_extra
from .outputs import (
    SUMMARY_COLUMNS,
    _Summary,
    clean_interrupted_render,
    render_outputs,
    tissue_totals,
)
from .progress import Progress
from .scene import Scene


@dataclasses.dataclass
class Result:
    """Outcome of :func:`run`.

    Attributes:
        tissue: the final tissue.
        history: ``{column: (steps,) array}`` of the per-step records (summary.csv's columns).
        frames: snapshot paths written (empty without ``out``).
        pictures: PNG paths (one per frame; the growth curve is ``out / "growth.png"``);
            movies: movie paths; out: the output directory or ``None``.
        scene: the scene that ran. interrupted: stopped by Ctrl-C.
        resumed_from: the checkpoint step a resumed run continued from (``None``: a fresh run).
    """

    tissue: object
    history: dict
    frames: list
    pictures: list
    movies: list
    out: Path | None
    scene: Scene
    interrupted: bool = False
    wall_s: float = 0.0
    resumed_from: int | None = None


def history_arrays(records: list) -> dict:
    """Records (dicts) -> ``{column: array}``; keys missing from a record give NaN."""
    cols = list(SUMMARY_COLUMNS) + [k for r in records for k in r if k not in SUMMARY_COLUMNS]
    cols = [c for c in dict.fromkeys(cols) if any(c in r for r in records)]
    out = {}
    for c in cols:
        vals = [r.get(c, math.nan) for r in records]
        try:
            out[c] = np.asarray(vals)
        except (ValueError, TypeError):
            out[c] = np.asarray(vals, dtype=object)
    return out


def _parse_cell(v: str):
    if v in ("True", "False"):
        return v == "True"
    for conv in (int, float):
        try:
            return conv(v)
        except ValueError:
            pass
    return v


class _SigintStop:
    """While active (main thread only), the first SIGINT sets :attr:`requested` (the run stops
    after the step in progress, with a checkpoint); a second one raises KeyboardInterrupt."""

    def __init__(self):
        self.requested = False
        self.old = None

    def _handler(self, signum, frame):
        if self.requested:
            raise KeyboardInterrupt
        self.requested = True

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            cur = signal.getsignal(signal.SIGINT)
            if cur is signal.default_int_handler:  # leave ignored or custom handlers alone
                self.old = signal.signal(signal.SIGINT, self._handler)
        return self

    def __exit__(self, *exc):
        if self.old is not None:
            signal.signal(signal.SIGINT, self.old)
        return False


def _drive(scene: Scene, sim, out: Path | None, *, start_step: int, progress: bool, stream,
           render, summary_rows=None, frames=None, resumed_from=None) -> Result:
    """Step ``sim`` to ``start_step + scene.steps`` (or ``max_cells``), writing outputs to
    ``out``; the common part of :func:`run` and :func:`resume`."""
    rcfg, ocfg = scene.data["run"], scene.data["output"]
    frames = list(frames or [])
    records = []
    summary = _Summary(out / "summary.csv", summary_rows) if out is not None else None
    write_snapshot = None
    if out is not None:
        from ..io.snapshot import write_snapshot

    def save(t):
        if write_snapshot is not None:
            p = out / "frames" / f"{t.step:06d}.npz"
            write_snapshot(p, t, extra=checkpoint_extra(sim, scene, start_step))
            if p not in frames:
                frames.append(p)

    last_saved = sim.tissue.step
    if resumed_from is None:
        save(sim.tissue)
    end_step = start_step + scene.steps
    every = rcfg["save_every"]
    max_cells = scene.max_cells
    bar = Progress(end_step - sim.tissue.step, stream=stream, enabled=progress,
                   start=sim.tissue.step, max_cells=max_cells, start_cells=sim.tissue.n_cells)
    chem_error = None
    if sim.chemistry is not None:
        from ..chemistry.solver import ChemistryError as chem_error
    t0 = time.perf_counter()
    interrupted = False
    in_step = False
    failure = None
    if sim.tissue.step < end_step and not (max_cells and sim.tissue.n_cells >= max_cells):
        # The first device call compiles the step programs (read from the persistent cache on
        # a later run): tens of seconds on a CPU, so say so.
        bar.say(f"step {sim.tissue.step + 1}: the first step compiles the step programs (a "
                "later run of this scene reads them from the compilation cache) ...")
    with _SigintStop() as sigint:
        try:
            while sim.tissue.step < end_step:
                if max_cells is not None and sim.tissue.n_cells >= max_cells:
                    break
                in_step = True
                # Up to the next frame (or the end): the steps between run on the device in
                # one program, returning early after a division (max_cells, frames). With
                # chemistry every step is a device call of its own anyway: one at a time, so
                # that each row gets the tissue's totals.
                step = sim.tissue.step
                n = 1 if sim.chemistry is not None else (
                    min(end_step, (step // every + 1) * every) - step)
                # the typed records as summary rows (the scene adds the tissue's totals)
                recs = [r.as_dict() for r in sim.advance(n)]
                in_step = False
                last = recs[-1]
                # The totals where the host holds the tissue: every chemistry step; else a
                # division or a frame of the save_every schedule (not an unscheduled last step,
                # so a run and a shorter one that is resumed to its length write the same rows).
                if sim.chemistry is not None or last.get("divisions") or last["step"] % every == 0:
                    last.update(tissue_totals(sim.tissue))
                records.extend(recs)
                if summary is not None:
                    for rec in recs:
                        summary.add(rec, write=False)
                    summary.add_done()
                rec = recs[-1]
                if rec["step"] % every == 0:
                    save(sim.tissue)
                    last_saved = sim.tissue.step
                for r in recs:
                    bar.update(r)
                if sigint.requested:
                    interrupted = True
                    break
        except KeyboardInterrupt:
            interrupted = True
        except BaseException as e:
            failure = e
            raise
        finally:
            # Checkpoint the last complete step, unless it is saved already or the stop came in
            # the middle of a step (a second Ctrl-C, or an error in the host topology update:
            # the tissue may be half-edited). A failed chemistry solve happens before any host
            # change, so the tissue is still the last complete step's.
            intact = not in_step or (chem_error is not None and isinstance(failure, chem_error))
            if intact and sim.tissue.step != last_saved:
                try:
                    sim.tissue.touch()
                    sim.tissue.validate()
                except ValueError:
                    pass
                else:
                    save(sim.tissue)
            if summary is not None:
                summary.close()
    wall = time.perf_counter() - t0
    what = "interrupted" if interrupted else "done"
    if resumed_from is not None:
        what += f" (resumed from step {resumed_from})"
    render = ocfg["pictures"] if render is None else render
    pictures, movies = [], []
    try:  # from here on the simulation is complete (or checkpointed): Ctrl-C says so
        capped = sum(bool(r.get("hit_cap")) for r in records)
        cap_note = (f"; {capped} of {len(records)} relaxations stopped at max_sweeps, not "
                    "relaxed (summary.csv: hit_cap)" if capped else "")
        bar.close(f"{what}: {sim.tissue.n_cells} cells, {sim.tissue.n_nodes} nodes after "
                  f"{sim.tissue.step} steps in {wall:.1f} s{cap_note}")
        if out is not None and render and frames:
            movie = " and the movie" if ocfg["movie"] else ""  # can take a while: say so
            bar.say(f"rendering {len(frames)} pictures{movie} into {out / 'pictures'} ...")
            try:
                pictures, movies = render_outputs(out, movie=ocfg["movie"])
                pictures = [p for p in pictures if p != out / "growth.png"]  # one per frame
            except ValueError as e:  # e.g. colour quantity a model did not provide
                if progress:
                    (stream or sys.stderr).write(
                        f"jaxleaf: warning: pictures not written: {e}\n")
    except KeyboardInterrupt:
        if out is None:
            raise
        clean_interrupted_render(out)
        raise RenderInterrupted(out, sim.tissue.step, interrupted) from None
    # A resumed run's history: the earlier rows (read back from summary.csv), then this run's.
    rows = [{k: _parse_cell(v) for k, v in r.items()} for r in summary_rows or []] + records
    return Result(tissue=sim.tissue, history=history_arrays(rows),
                  frames=frames, pictures=pictures, movies=movies, out=out, scene=scene,
                  interrupted=interrupted, wall_s=wall, resumed_from=resumed_from)


