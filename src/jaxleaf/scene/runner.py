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

The code: :mod:`~jaxleaf.scene.outputs` (the files), :mod:`~jaxleaf.scene.progress` (the
display), :mod:`~jaxleaf.scene.checkpoint` (resume information), :mod:`~jaxleaf.scene.drive`
(the run loop); this module holds the entry points :func:`run` and :func:`resume` and re-exports
the others' names (the historical import path).
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

from .checkpoint import CHECKPOINT_VERSION as CHECKPOINT_VERSION
from .checkpoint import ResumeError as ResumeError
from .checkpoint import _frame_step as _frame_step
from .checkpoint import checkpoint_extra as checkpoint_extra
from .checkpoint import list_frames as list_frames
from .drive import RenderInterrupted as RenderInterrupted
from .drive import Result as Result
from .drive import _drive as _drive
from .drive import _parse_cell as _parse_cell
from .drive import _SigintStop as _SigintStop
from .drive import history_arrays as history_arrays
from .outputs import _TEMP_PATTERNS as _TEMP_PATTERNS
from .outputs import RUN_OUTPUTS as RUN_OUTPUTS
from .outputs import SUMMARY_COLUMNS as SUMMARY_COLUMNS
from .outputs import _clear_outputs as _clear_outputs
from .outputs import _remove_temporaries as _remove_temporaries
from .outputs import _Summary as _Summary
from .outputs import holds_run as holds_run
from .outputs import make_out as make_out
from .outputs import prepare_out as prepare_out
from .outputs import render_outputs as render_outputs
from .outputs import tissue_totals as tissue_totals
from .outputs import versions as versions
from .outputs import write_scene_toml as write_scene_toml
from .outputs import write_versions as write_versions
from .progress import Progress as Progress
from .progress import _notebook_stream as _notebook_stream
from .scene import Scene as Scene
from .scene import SceneError as SceneError
from .scene import dumps_toml as dumps_toml
from .scene import load_scene as load_scene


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
    if sim.chemistry is not None and bool(extra.get("chem_has_ref_area", False)):
        # the dilution reference of the interrupted run (a snapshot's tissue does not hold it)
        tissue.ref_area = np.asarray(extra["chem_ref_area"], float).copy()
    # The capacity the interrupted run had at this step (Simulation alone would choose fresh
    # headroom: same numbers, different rounding, different program); colours are the tissue's.
    sim.state = pack(tissue, cap, sim.dtype)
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
