"""The run driver: scene -> :class:`Simulation` -> output directory.

Output directory layout (``run(scene, out=DIR)``)::

    DIR/scene.toml          the resolved scene (every default written out; re-runnable)
    DIR/summary.csv         one row per growth step (step, time, cells, nodes, energy, sweeps, ...)
    DIR/frames/NNNNNN.npz   snapshots (jaxleaf._snapshot), step 0 and every run.save_every steps
                            and the last step
    DIR/pictures/NNNNNN.png one picture per snapshot (output.pictures)
    DIR/movie.gif           the pictures as a movie (output.movie); movie.mp4 too if ffmpeg exists

Everything is validated (the scene is loaded and its tissue built) before DIR is created, so a bad
scene never leaves a half-written directory. DIR may already hold an earlier jaxleaf run (it has
a ``scene.toml``): its outputs are replaced. A non-empty directory that is not a run is refused.
"""

from __future__ import annotations

import csv
import dataclasses
import math
import shutil
import sys
import time
from pathlib import Path

import numpy as np

from ._scene import Scene, SceneError, load_scene

#: First columns of summary.csv (other record keys, e.g. chemistry solver info, follow).
SUMMARY_COLUMNS = ("step", "time", "cells", "nodes", "energy", "sweeps", "proposals",
                   "accept_rate", "hit_cap", "divisions", "wall_s")
RUN_OUTPUTS = ("scene.toml", "summary.csv", "frames", "pictures", "movie.gif", "movie.mp4")


@dataclasses.dataclass
class Result:
    """Outcome of :func:`run`.

    Attributes:
        tissue: the final tissue.
        history: ``{column: (steps,) array}`` of the per-step records (summary.csv's columns).
        frames: snapshot paths written (empty without ``out``).
        pictures: PNG paths; movies: movie paths; out: the output directory or ``None``.
        scene: the scene that ran. interrupted: stopped by Ctrl-C.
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


class Progress:
    """A small progress display: a bar with steps, cells and ETA on a terminal, log lines else."""

    def __init__(self, total: int, stream=None, enabled: bool = True, width: int = 28):
        self.total, self.width = max(int(total), 1), width
        self.stream = stream if stream is not None else sys.stderr
        self.enabled = enabled
        self.tty = enabled and hasattr(self.stream, "isatty") and self.stream.isatty()
        self.t0 = time.perf_counter()
        self.last_log = -math.inf
        self.log_every = max(1, self.total // 20)

    @staticmethod
    def _fmt(s: float) -> str:
        s = int(round(s))
        if s >= 3600:
            return f"{s // 3600}:{s // 60 % 60:02d}:{s % 60:02d}"
        return f"{s // 60}:{s % 60:02d}"

    def update(self, rec: dict) -> None:
        if not self.enabled:
            return
        step, el = rec["step"], time.perf_counter() - self.t0
        done = min(step, self.total)
        eta = el / done * (self.total - done) if done else 0.0
        if self.tty:
            n = int(self.width * done / self.total)
            bar = "#" * n + "." * (self.width - n)
            self.stream.write(f"\r[{bar}] {done}/{self.total} steps  {rec['cells']} cells  "
                              f"{self._fmt(el)} elapsed  ETA {self._fmt(eta)}   ")
            self.stream.flush()
        elif step == 1 or step % self.log_every == 0 or el - self.last_log > 10:
            self.last_log = el
            self.stream.write(f"step {step}/{self.total} cells {rec['cells']} nodes {rec['nodes']} "
                              f"energy {rec['energy']:.6g} sweeps {rec['sweeps']} "
                              f"elapsed {el:.1f}s eta {eta:.0f}s\n")
            self.stream.flush()

    def close(self, msg: str = "") -> None:
        if not self.enabled:
            return
        if self.tty:
            self.stream.write("\n")
        if msg:
            self.stream.write(msg + "\n")
        self.stream.flush()


def prepare_out(out, file="<out>") -> Path:
    """Check an output directory can be used (call before creating anything)."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise SceneError(file, "--out", f"{out} exists and is not a directory")
    if out.is_dir() and any(out.iterdir()) and not (out / "scene.toml").is_file():
        raise SceneError(file, "--out", f"{out} is a non-empty directory that is not a jaxleaf "
                         "run; choose another --out")
    return out


def _clear_outputs(out: Path) -> None:
    for name in RUN_OUTPUTS:
        p = out / name
        if p.is_dir():
            shutil.rmtree(p)
        elif p.exists():
            p.unlink()


class _Summary:
    """summary.csv written row by row (so a killed run keeps its history), rewritten at the end
    if later records brought new columns."""

    def __init__(self, path: Path):
        self.path, self.f, self.w, self.cols = path, None, None, None

    def add(self, rec: dict) -> None:
        if self.f is None:
            self.cols = [c for c in SUMMARY_COLUMNS if c in rec] + [
                k for k in rec if k not in SUMMARY_COLUMNS]
            self.f = open(self.path, "w", newline="")
            self.w = csv.DictWriter(self.f, self.cols, extrasaction="ignore")
            self.w.writeheader()
        self.w.writerow(rec)
        self.f.flush()

    def close(self, records: list) -> None:
        if self.f is not None:
            self.f.close()
        keys = {k for r in records for k in r}
        if self.cols is not None and keys - set(self.cols):
            cols = list(history_arrays(records))
            with open(self.path, "w", newline="") as f:
                w = csv.DictWriter(f, cols)
                w.writeheader()
                w.writerows(records)


def run(scene, out=None, progress: bool = True, stream=None, render: bool | None = None,
        **overrides) -> Result:
    """Run a scene.

    Args:
        scene: a :class:`Scene` or a scene file path (then ``overrides`` go to :func:`load_scene`).
        out: output directory (see the module docstring), or ``None`` to write nothing.
        progress: show a progress bar (terminal) or log lines (otherwise) on ``stream``
            (default stderr).
        render: write pictures and the movie (default: the scene's ``output.pictures``).
    Returns:
        :class:`Result`.
    Raises:
        SceneError: invalid scene or output directory (nothing written).
    """
    if not isinstance(scene, Scene):
        scene = load_scene(scene, **overrides)
    elif overrides:
        raise TypeError("overrides apply to a scene path; pass them to load_scene instead")
    sim = scene.simulation()  # builds every engine object before anything is written
    rcfg, ocfg = scene.data["run"], scene.data["output"]
    frames, pictures, movies, records = [], [], [], []
    summary = None
    write_snapshot = None
    if out is not None:
        out = prepare_out(out, scene.path)
        from ._snapshot import write_snapshot

        out.mkdir(parents=True, exist_ok=True)
        _clear_outputs(out)
        (out / "frames").mkdir()
        tmp = out / ".scene.toml.tmp"
        tmp.write_text(scene.to_toml())
        tmp.replace(out / "scene.toml")
        summary = _Summary(out / "summary.csv")

    def save(t):
        if write_snapshot is not None:
            p = out / "frames" / f"{t.step:06d}.npz"
            write_snapshot(p, t, extra={"seed": np.asarray(scene.seed)})
            frames.append(p)

    save(sim.tissue)
    bar = Progress(scene.steps, stream=stream, enabled=progress)
    every = rcfg["save_every"]
    last_saved = sim.tissue.step

    def callback(s, rec):
        nonlocal last_saved
        records.append(rec)
        if summary is not None:
            summary.add(rec)
        if rec["step"] % every == 0:
            save(s.tissue)
            last_saved = s.tissue.step
        bar.update(rec)

    t0 = time.perf_counter()
    interrupted = False
    try:
        sim.run(scene.steps, max_cells=scene.max_cells, callback=callback)
    except KeyboardInterrupt:
        interrupted = True
    finally:
        # Keep the last state (also after Ctrl-C or a failed step), unless the stop came in the
        # middle of a topology edit and the tissue is not consistent.
        if sim.tissue.step != last_saved:
            try:
                sim.tissue.touch()
                sim.tissue.validate()
            except ValueError:
                pass
            else:
                save(sim.tissue)
        if summary is not None:
            summary.close(records)
    wall = time.perf_counter() - t0
    bar.close(f"{'interrupted' if interrupted else 'done'}: {sim.tissue.n_cells} cells, "
              f"{sim.tissue.n_nodes} nodes after {sim.tissue.step} steps in {wall:.1f} s")
    render = ocfg["pictures"] if render is None else render
    if out is not None and render and frames:
        from ._render import render_run

        try:
            pictures, movies = render_run(out, movie=ocfg["movie"])
        except ValueError as e:  # e.g. colour quantity a model did not provide
            if progress:
                (stream or sys.stderr).write(f"jaxleaf: warning: pictures not written: {e}\n")
    return Result(tissue=sim.tissue, history=history_arrays(records), frames=frames,
                  pictures=pictures, movies=movies, out=out, scene=scene,
                  interrupted=interrupted, wall_s=wall)
