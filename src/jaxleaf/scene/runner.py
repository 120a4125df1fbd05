"""The run driver: scene -> :class:`Simulation` -> output directory; resuming a run.

Output directory layout (``run(scene, out=DIR)``)::

    DIR/scene.toml          the resolved scene (every default written out; re-runnable); a
                            tissue file it starts from is copied to DIR/input/ and named
                            relative to DIR, so the folder can be moved and still resumed
    DIR/versions.json       jaxleaf, JAX, jaxlib, diffrax, equinox, optax, NumPy and Python
                            versions, platform, JAX backend and device, command line, start
                            time (a resumed run appends its own record under "resumed")
    DIR/summary.csv         one row per growth step (step, time, cells, nodes, energy, sweeps,
                            ..., tissue_area and total_<chemical> amounts: see tissue_totals)
    DIR/frames/NNNNNN.npz   snapshots (jaxleaf.io.snapshot), step 0 and every run.save_every steps
                            and the last step; every one is a checkpoint (see below)
    DIR/pictures/NNNNNN.png one picture per snapshot (output.pictures)
    DIR/movie.gif           the pictures as a movie (output.movie); movie.mp4 too if ffmpeg exists

Everything is validated (the scene is loaded and its tissue built) before DIR is created, so a bad
scene never leaves a half-written directory. A DIR that already holds a jaxleaf run (it has a
``scene.toml``) is refused unless ``overwrite=True`` (the CLI's ``--overwrite``): then its outputs
are replaced. A non-empty directory that is not a run is always refused.

Runs that lose nothing:

- Every file is written atomically: to a hidden temporary file (or directory) beside it, then
  renamed over it. ``summary.csv`` is rewritten that way after every step, snapshots by
  :func:`jaxleaf.io.snapshot.write_snapshot`, the pictures are rendered into a hidden staging
  directory that replaces ``pictures/`` in one rename, the movies are renamed into place. A run
  killed at any moment (even by SIGKILL) leaves only complete files (plus hidden temporaries,
  which the next run or resume removes).
- Each snapshot is a checkpoint: besides the tissue (positions, rings, chemicals, wall state,
  step, time and the node colours of the checkerboard sweep) it stores, as ``extra_*`` arrays,
  the seed, the device capacity, the step the run started from and the chemistry's dilution
  reference areas. The key of step ``s`` is ``fold_in(PRNGKey(seed), s)`` (see
  :mod:`jaxleaf.mechanics.simulate`), so :func:`resume` continues from the last checkpoint
  bit-identically to an uninterrupted run with the same seed.
- Ctrl-C (SIGINT) stops after the step in progress and writes a checkpoint of it (a second Ctrl-C
  stops at once; the last complete checkpoint stays). A failed chemistry solve (ChemistryError)
  leaves the tissue of the last complete step, which is checkpointed before the error propagates.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import math
import os
import shutil
import signal
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from ..io.atomic import atomic_write_text
from .scene import Scene, SceneError, dumps_toml, load_scene


def tissue_totals(tissue) -> dict:
    """``tissue_area`` (sum of the cell areas, length units squared) and ``total_<chemical>``
    per cell chemical (its amount: sum over cells of concentration times area) of a tissue,
    for summary.csv (every step with chemistry; the division steps and the save_every frame
    steps of a mechanics-only run, whose steps in between stay on the device)."""
    areas = tissue.areas()
    out = {"tissue_area": float(areas.sum())}
    for i, name in enumerate(tissue.chem_names):
        out[f"total_{name}"] = float(np.dot(tissue.chem[:, i], areas))
    return out


#: First columns of summary.csv (other record keys, e.g. chemistry solver info, follow).
SUMMARY_COLUMNS = ("step", "time", "cells", "nodes", "tissue_area", "energy", "sweeps",
                   "proposals", "accept_rate", "hit_cap", "divisions", "wall_s")
RUN_OUTPUTS = ("scene.toml", "versions.json", "input", "summary.csv", "frames", "pictures",
               "movie.gif", "movie.mp4")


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


def _notebook_stream(stream) -> bool:
    """A Jupyter kernel's output stream: it redraws a line on ``\\r`` as a terminal does."""
    return type(stream).__module__.split(".")[0] == "ipykernel"


class Progress:
    """A small progress display: a bar with steps, cells and ETA on a terminal (or in a Jupyter
    notebook), log lines else.

    The ETA is honest about ``max_cells``: a run stops at ``total`` steps or when the tissue has
    ``max_cells`` cells, whichever comes first. Cells grow about exponentially, so the steps to
    ``max_cells`` are estimated from the growth rate so far (``log(cells / start_cells)`` per
    step) and the time per step from the recent steps (the first step compiles: it is left out
    once there are later ones); the bar shows the larger of the two fractions done.
    """

    def __init__(self, total: int, stream=None, enabled: bool = True, width: int = 28,
                 start: int = 0, max_cells: int | None = None, start_cells: int | None = None):
        self.total, self.width = max(int(total), 1), width
        self.start = int(start)  # step number the run starts from (resumed runs, snapshots)
        self.max_cells = int(max_cells) if max_cells else None
        self.start_cells = int(start_cells) if start_cells else None
        self.stream = stream if stream is not None else sys.stderr
        self.enabled = enabled
        self.tty = enabled and ((hasattr(self.stream, "isatty") and self.stream.isatty())
                                or _notebook_stream(self.stream))
        self.t0 = time.perf_counter()
        self.last_log = -math.inf
        self.log_every = max(1, self.total // 20)
        self.times: list = []  # (steps done, elapsed s) per update, for the recent rate

    @staticmethod
    def _fmt(s: float) -> str:
        s = int(round(s))
        if s >= 3600:
            return f"{s // 3600}:{s // 60 % 60:02d}:{s % 60:02d}"
        return f"{s // 60}:{s % 60:02d}"

    def estimate(self, done: int, cells: int, el: float) -> tuple:
        """``(fraction done, seconds left, limited by max_cells)`` after ``done`` steps."""
        steps_left, frac, by_cells = self.total - done, done / self.total, False
        c0, cmax = self.start_cells, self.max_cells
        if cmax and c0 and done and cmax > c0:
            frac_c = math.log(max(cells, c0) / c0) / math.log(cmax / c0)
            if cells > c0:
                rate = math.log(cells / c0) / done  # log-cells per step so far
                left_c = max(math.log(cmax / cells) / rate, 0.0)
                if left_c < steps_left:
                    steps_left, by_cells = left_c, True
            frac = min(max(frac, frac_c), 1.0)
        # Seconds per step over the later half of the time since the first step (which also
        # compiled); steps come back from the device in chunks, so measure over time, not over
        # updates. Before a second point: the first step's time.
        ref = self.times[0] if self.times else (0, 0.0)
        mid = next((p for p in self.times if p[1] >= (ref[1] + el) / 2), ref)
        if done > mid[0] and el > mid[1]:
            ref = mid
        per = (el - ref[1]) / (done - ref[0]) if done > ref[0] and el > ref[1] else (
            el / done if done else 0.0)
        return frac, per * steps_left, by_cells

    def update(self, rec: dict) -> None:
        if not self.enabled:
            return
        step, el = rec["step"] - self.start, time.perf_counter() - self.t0
        done = min(max(step, 0), self.total)
        self.times.append((done, el))
        frac, eta, by_cells = self.estimate(done, int(rec["cells"]), el)
        to = f" to {self.max_cells} cells" if by_cells else ""
        # Step numbers are the run's own (a resumed run goes on from its checkpoint: 4/6, not
        # 1/3); the bar and the ETA count this session's steps.
        at, end = self.start + done, self.start + self.total
        if self.tty:
            n = int(self.width * frac)
            bar = "#" * n + "." * (self.width - n)
            self.stream.write(f"\r[{bar}] {at}/{end} steps  {rec['cells']} cells  "
                              f"{self._fmt(el)} elapsed  ETA {self._fmt(eta)}{to}   ")
            self.stream.flush()
        elif step == 1 or step % self.log_every == 0 or el - self.last_log > 10:
            self.last_log = el
            self.stream.write(f"step {at}/{end} cells {rec['cells']} nodes {rec['nodes']} "
                              f"energy {rec['energy']:.6g} sweeps {rec['sweeps']} "
                              f"elapsed {el:.1f}s eta {eta:.0f}s{to}\n")
            self.stream.flush()

    def say(self, msg: str) -> None:
        """A line saying what a long phase does (compiling, rendering), before it starts."""
        if self.enabled:
            self.stream.write(msg + "\n")
            self.stream.flush()

    def close(self, msg: str = "") -> None:
        if not self.enabled:
            return
        if self.tty:
            self.stream.write("\n")
        if msg:
            self.stream.write(msg + "\n")
        self.stream.flush()


def holds_run(out) -> bool:
    """Whether directory ``out`` holds a jaxleaf run (its ``scene.toml``)."""
    return (Path(out) / "scene.toml").is_file()


def prepare_out(out, file="<out>", overwrite: bool = False) -> Path:
    """Check an output directory can be used (call before creating anything).

    Refused (:class:`SceneError`, one line): a file, a path under a file, a directory that cannot
    be created or written, a non-empty directory that is not a jaxleaf run, and a directory that
    holds a run unless ``overwrite`` (the CLI's ``--overwrite``): a finished run is never
    replaced silently."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise SceneError(file, "--out", f"{out} exists and is not a directory")
    if out.is_dir():
        if holds_run(out):
            if not overwrite:
                raise SceneError(file, "--out", f"{out} already holds a jaxleaf run; pass "
                                 "--overwrite to replace it, or choose another --out")
        elif any(out.iterdir()):
            raise SceneError(file, "--out", f"{out} is a non-empty directory that is not a "
                             "jaxleaf run; choose another --out")
        if not os.access(out, os.W_OK | os.X_OK):
            raise SceneError(file, "--out", f"{out}: permission denied (cannot write there)")
        return out
    # Not there yet: the nearest existing ancestor must be a directory we can create in.
    parent = out.absolute().parent
    while not parent.exists() and parent != parent.parent:
        parent = parent.parent
    if not parent.is_dir():
        raise SceneError(file, "--out", f"cannot create {out}: {parent} is not a directory")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise SceneError(file, "--out", f"cannot create {out}: permission denied in {parent}")
    return out


def make_out(out, file="<out>") -> None:
    """``out.mkdir(parents=True)``, an OSError turned into a one-line :class:`SceneError`
    (e.g. ``/proc/x``: a directory the kernel does not let anyone create)."""
    try:
        Path(out).mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise SceneError(file, "--out", f"cannot create {out}: {e.strerror or e}") from None


#: Hidden temporaries a killed run can leave behind (removed by the next run, resume or render).
_TEMP_PATTERNS = (".render-*", ".pictures-old-*", ".*.tmp", ".movie_frames.txt")


def _remove_temporaries(out: Path) -> None:
    for d in (out, out / "frames"):
        if not d.is_dir():
            continue
        for pat in _TEMP_PATTERNS:
            for p in d.glob(pat):
                if p.is_dir() and not p.is_symlink():
                    shutil.rmtree(p, ignore_errors=True)
                else:
                    p.unlink(missing_ok=True)


def _clear_outputs(out: Path) -> None:
    _remove_temporaries(out)
    for name in RUN_OUTPUTS:
        p = out / name
        if p.is_dir():
            shutil.rmtree(p)
        elif p.exists():
            p.unlink()


def write_scene_toml(out: Path, scene: Scene) -> None:
    """``out/scene.toml``, the resolved scene, with a tissue file (``tissue.snapshot`` /
    ``tissue.leafml``) copied into ``out/input/`` and named relative to ``out``: the run folder
    is self-contained, so it can be moved or copied and still be resumed or rerun."""
    import copy

    data = copy.deepcopy(scene.data)
    t = data.get("tissue", {})
    for k in ("snapshot", "leafml"):
        if k not in t:
            continue
        src = Path(t[k])
        try:
            rel = src.resolve().relative_to(out.resolve())
        except ValueError:  # outside the run folder: copy it in
            (out / "input").mkdir(exist_ok=True)
            dst = out / "input" / src.name
            shutil.copyfile(src, dst)
            rel = dst.relative_to(out)
        t[k] = rel.as_posix()
    atomic_write_text(out / "scene.toml", dumps_toml(data), fsync=True)


def versions() -> dict:
    """The software a run used: jaxleaf, JAX, jaxlib, diffrax, equinox, NumPy, Python, the OS."""
    import platform
    from importlib import metadata

    out = {}
    for name in ("jaxleaf", "jax", "jaxlib", "diffrax", "equinox", "optax", "numpy"):
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = None
    out["python"] = platform.python_version()
    out["platform"] = platform.platform()
    return out


def write_versions(out: Path, sim=None, resumed_from: int | None = None) -> None:
    """``out/versions.json``: :func:`versions`, the JAX backend and device, the command line and
    the start time of the run; a resumed run appends the same record to ``"resumed"``."""
    import json

    rec = versions()
    try:
        import jax

        dev = jax.devices()[0]
        rec["backend"] = jax.default_backend()
        rec["device"] = getattr(dev, "device_kind", "") or dev.platform
        rec["device_count"] = jax.device_count()
        rec["x64"] = bool(jax.config.jax_enable_x64)
    except Exception:  # noqa: BLE001 - the record is informative only
        pass
    if sim is not None:
        rec["dtype"] = str(np.dtype(sim.dtype))
    rec["command"] = list(sys.argv)
    rec["started"] = time.strftime("%Y-%m-%dT%H:%M:%S%z")
    path = out / "versions.json"
    if resumed_from is not None:
        try:
            old = json.loads(path.read_text())
        except (OSError, ValueError):
            old = {}
        rec["from_step"] = int(resumed_from)
        old.setdefault("resumed", []).append(rec)
        rec = old
    atomic_write_text(path, json.dumps(rec, indent=1) + "\n")


class _Summary:
    """summary.csv, rewritten atomically after every step (so a killed run keeps its history and
    never a half-written row). ``rows`` are earlier rows (dicts of strings, from a resumed run)."""

    def __init__(self, path: Path, rows: list | None = None):
        self.path = path
        self.rows = list(rows or [])
        self.cols = list(self.rows[0]) if self.rows else None
        self.lines = []
        if self.rows:
            self._format_all()

    def _line(self, rec: dict) -> str:
        buf = io.StringIO()
        csv.DictWriter(buf, self.cols, extrasaction="ignore").writerow(rec)
        return buf.getvalue()

    def _format_all(self) -> None:
        self.lines = [self._line(r) for r in self.rows]

    def _write(self, fsync: bool = False) -> None:
        buf = io.StringIO()
        csv.writer(buf).writerow(self.cols)
        atomic_write_text(self.path, buf.getvalue() + "".join(self.lines), fsync)

    def add(self, rec: dict, write: bool = True) -> None:
        if self.cols is None:
            self.cols = [c for c in SUMMARY_COLUMNS if c in rec] + [
                k for k in rec if k not in SUMMARY_COLUMNS]
        self.rows.append(rec)
        new = [k for k in rec if k not in self.cols]
        if new:  # a later record brought new columns: re-format every row
            cols = self.cols + new
            self.cols = [c for c in SUMMARY_COLUMNS if c in cols] + [
                c for c in cols if c not in SUMMARY_COLUMNS]
            self._format_all()
        else:
            self.lines.append(self._line(rec))
        if write:
            self._write()

    def add_done(self) -> None:
        """Write the file after ``add(..., write=False)`` calls."""
        if self.cols is not None:
            self._write()

    def close(self, records: list | None = None) -> None:
        if self.cols is not None:
            self._write(fsync=True)


# ----------------------------------------------------------------------------- checkpoints
#: Version of the resume information stored in every snapshot's ``extra``.
CHECKPOINT_VERSION = 1


class RenderInterrupted(KeyboardInterrupt):
    """Ctrl-C while the pictures were rendered: the simulation itself was complete (or stopped
    with a checkpoint, ``stopped``) and every frame is saved; ``jaxleaf render DIR`` redraws."""

    def __init__(self, out, step: int, stopped: bool = False):
        super().__init__(str(out))
        self.out, self.step, self.stopped = Path(out), int(step), stopped


class ResumeError(ValueError):
    """A run directory cannot be resumed; the message (one line) names the file and the problem."""


def checkpoint_extra(sim, scene: Scene, start_step: int) -> dict:
    """The run state a resumed run needs beyond the tissue (stored as snapshot ``extra``)."""
    extra = {
        "checkpoint_version": np.int64(CHECKPOINT_VERSION),
        "seed": np.asarray(scene.seed),
        "capacity": np.asarray(tuple(sim.capacity), np.int64),
        "start_step": np.int64(start_step),
        "dtype": np.asarray(scene.data["run"]["dtype"]),
    }
    chem = sim.chemistry
    if chem is not None:
        # Chemistry keeps the cell areas of its last solve (dilution by growth): host state that
        # the tissue does not carry.
        ref = getattr(chem, "_ref_area", None)
        extra["chem_has_ref_area"] = np.bool_(ref is not None)
        extra["chem_ref_area"] = np.asarray(ref if ref is not None else np.zeros(0), np.float64)
    return extra


def _frame_step(p: Path) -> int:
    try:
        return int(p.stem)
    except ValueError:
        return -1


def list_frames(out: Path) -> list:
    """``out/frames/*.npz`` sorted by step (hidden temporaries excluded)."""
    frames = [p for p in (Path(out) / "frames").glob("*.npz") if not p.name.startswith(".")]
    return sorted((p for p in frames if _frame_step(p) >= 0), key=_frame_step)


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


# ----------------------------------------------------------------------------- rendering
def render_outputs(out, color_by: str | None = None, walls_by: str | None = None,
                   fps: int | None = None, dpi: int | None = None, movie: bool = True,
                   **options):
    """:func:`jaxleaf.io.render.render_run` on a run directory, atomically: the pictures are
    rendered into a hidden staging directory that then replaces ``out/pictures`` in one rename,
    and the movies and the growth curve (``growth.png``) are renamed into place. ``options``:
    the colour-scale options of ``render_run``. Returns ``(png_paths, movie_paths)``; raises
    ValueError like ``render_run``."""
    from ..io.render import render_run

    out = Path(out)
    _remove_temporaries(out)
    stage = Path(tempfile.mkdtemp(prefix=".render-", dir=out))
    try:
        (stage / "frames").symlink_to((out / "frames").resolve(), target_is_directory=True)
        for name in ("scene.toml", "summary.csv"):
            if (out / name).is_file():
                shutil.copy2(out / name, stage / name)
        try:
            pngs, movies = render_run(stage, color_by=color_by, walls_by=walls_by, fps=fps,
                                      dpi=dpi, movie=movie, **options)
        except ValueError as e:  # name the run directory, not the staging one
            raise ValueError(str(e).replace(str(stage), str(out))) from None
        pics = out / "pictures"
        old = None
        if pics.exists():
            old = out / f".pictures-old-{os.getpid()}"
            pics.rename(old)
        (stage / "pictures").rename(pics)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
        final, growth = [], []
        for m in movies + [p for p in pngs if Path(p).parent == stage]:  # + growth.png
            os.replace(m, out / Path(m).name)
            (final if m in movies else growth).append(out / Path(m).name)
        return [pics / Path(p).name for p in pngs if Path(p).parent != stage] + growth, final
    finally:
        shutil.rmtree(stage, ignore_errors=True)  # the frames link is removed, not followed


# ----------------------------------------------------------------------------- driving a run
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
                recs = sim.advance(n)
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
        raise RenderInterrupted(out, sim.tissue.step, interrupted) from None
    # A resumed run's history: the earlier rows (read back from summary.csv), then this run's.
    rows = [{k: _parse_cell(v) for k, v in r.items()} for r in summary_rows or []] + records
    return Result(tissue=sim.tissue, history=history_arrays(rows),
                  frames=frames, pictures=pictures, movies=movies, out=out, scene=scene,
                  interrupted=interrupted, wall_s=wall, resumed_from=resumed_from)


def run(scene, out=None, progress: bool = True, stream=None, render: bool | None = None,
        overwrite: bool = False, **overrides) -> Result:
    """Run a scene.

    Args:
        scene: a :class:`Scene` or a scene file path (then ``overrides`` go to :func:`load_scene`).
        out: output directory (see the module docstring), or ``None`` to write nothing.
        progress: show a progress bar (terminal) or log lines (otherwise) on ``stream``
            (default stderr).
        render: write pictures and the movie (default: the scene's ``output.pictures``).
        overwrite: replace the run that ``out`` already holds (without it, such an ``out`` is
            refused: a finished run is never deleted silently).
    Returns:
        :class:`Result`.
    Raises:
        SceneError: invalid scene or output directory (nothing written).
    """
    if not isinstance(scene, Scene):
        scene = load_scene(scene, **overrides)
    elif overrides:
        raise TypeError("overrides apply to a scene path; pass them to load_scene instead")
    if out is not None:
        out = prepare_out(out, scene.path, overwrite=overwrite)
    sim = scene.simulation()  # builds every engine object before anything is written
    if out is not None:
        make_out(out, scene.path)
        _clear_outputs(out)
        (out / "frames").mkdir()
        write_scene_toml(out, scene)
        write_versions(out, sim)
    return _drive(scene, sim, out, start_step=sim.tissue.step, progress=progress, stream=stream,
                  render=render)


#: Scene keys a resumed run may change (they do not change the simulated dynamics).
RESUME_SETTABLE = ("run.steps", "run.max_cells", "run.save_every", "output.")


def resume(out, progress: bool = True, stream=None, render: bool | None = None,
           sets: list | tuple = ()) -> Result:
    """Continue the interrupted run in directory ``out`` from its last checkpoint.

    The scene is ``out/scene.toml``; the last snapshot in ``out/frames`` gives the tissue, the
    step (so the RNG key, ``fold_in(PRNGKey(seed), step)``), the device capacity, the node colours
    and the chemistry's dilution reference, so the continued run is bit-identical to one that was
    never interrupted. Rows of ``summary.csv`` after the checkpoint are dropped (their steps are
    run again). ``sets`` (``"section.key=value"``) may change only :data:`RESUME_SETTABLE` keys,
    e.g. ``run.steps`` to extend a finished run.

    Raises:
        ResumeError: ``out`` is not a resumable run (one line naming the file and the problem).
        SceneError: its ``scene.toml`` (or a ``--set``) is invalid.
    """
    from ..io.snapshot import read_snapshot
    from ..tissue.packing import Capacity, pack

    out = Path(out)
    if not out.is_dir():
        raise ResumeError(f"{out}: no such run directory")
    if not (out / "scene.toml").is_file():
        raise ResumeError(f"{out}: not a jaxleaf run directory (no scene.toml)")
    for item in sets:
        key = item.split("=", 1)[0].strip()
        if not any(key == k or (k.endswith(".") and key.startswith(k)) for k in RESUME_SETTABLE):
            raise ResumeError(f"{out}: --set {key}: cannot change on --resume (it would change "
                              f"the simulation); allowed: {', '.join(RESUME_SETTABLE)}*")
    scene = load_scene(out / "scene.toml", sets=list(sets))
    _remove_temporaries(out)
    frames = list_frames(out)
    if not frames:
        raise ResumeError(f"{out}: no checkpoint to resume from (no snapshots in "
                          f"{out / 'frames'})")
    ckpt = frames[-1]
    try:
        tissue, extra = read_snapshot(ckpt, with_extra=True)
    except ValueError as e:  # SnapshotError: one line naming the file
        raise ResumeError(f"{e}; remove it to resume from the checkpoint before it") from None
    if "checkpoint_version" not in extra or "capacity" not in extra:
        raise ResumeError(f"{ckpt}: has no resume information (written by an older jaxleaf); "
                          "start the run again")
    if int(extra["checkpoint_version"]) > CHECKPOINT_VERSION:
        raise ResumeError(f"{ckpt}: checkpoint version {int(extra['checkpoint_version'])} is "
                          f"newer than this jaxleaf reads ({CHECKPOINT_VERSION})")
    if int(extra["seed"]) != scene.seed:
        raise ResumeError(f"{ckpt}: written with seed {int(extra['seed'])} but "
                          f"{out / 'scene.toml'} has run.seed = {scene.seed}")
    if "dtype" in extra and str(extra["dtype"]) != scene.data["run"]["dtype"]:
        raise ResumeError(f"{ckpt}: written with dtype {extra['dtype']} but "
                          f"{out / 'scene.toml'} has run.dtype = {scene.data['run']['dtype']}")
    try:
        cap = Capacity(*[int(x) for x in np.asarray(extra["capacity"]).tolist()])
    except TypeError:
        raise ResumeError(f"{ckpt}: corrupt checkpoint (capacity "
                          f"{np.asarray(extra['capacity']).tolist()})") from None
    step = tissue.step
    sim = scene.simulation(tissue)
    # The capacity the interrupted run had at this step (Simulation alone would choose fresh
    # headroom: same numbers, different rounding, different program); colours are the tissue's.
    sim.state = pack(tissue, cap, sim.dtype)
    if sim.chemistry is not None and bool(extra.get("chem_has_ref_area", False)):
        sim.chemistry._ref_area = np.asarray(extra["chem_ref_area"], float).copy()
    # Drop what came after the checkpoint: frames (none, normally) and summary rows.
    for p in frames:
        if _frame_step(p) > step:
            p.unlink()
    frames = [p for p in frames if _frame_step(p) <= step]
    rows = []
    if (out / "summary.csv").is_file():
        with open(out / "summary.csv", newline="") as f:
            rows = [r for r in csv.DictReader(f) if r.get("step", "").isdigit()
                    and int(r["step"]) <= step]
    if sets:
        write_scene_toml(out, scene)
    write_versions(out, sim, resumed_from=step)
    return _drive(scene, sim, out, start_step=int(extra["start_step"]), progress=progress,
                  stream=stream, render=render, summary_rows=rows, frames=frames,
                  resumed_from=step)
