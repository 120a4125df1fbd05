"""The files of a run directory (layout: :mod:`jaxleaf.scene.runner`): checking and creating
``--out``, clearing a previous run's outputs and a killed run's hidden temporaries,
``scene.toml`` (self-contained: input files copied in), ``versions.json``, ``summary.csv``
(rewritten atomically after every step, :class:`_Summary`, with :func:`tissue_totals`), and the
pictures and movies (:func:`render_outputs`, rendered into a staging directory and renamed into
place).
"""

from __future__ import annotations

import csv
import io
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ..io.atomic import atomic_write_text
from .schema import SceneError
from .toml_writer import dumps_toml

if TYPE_CHECKING:
    from .scene import Scene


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


def clean_interrupted_render(out: Path) -> None:
    """After a Ctrl-C inside :func:`render_outputs`: put the previous pictures back if the
    interrupt came between moving them aside and renaming the new ones in, and remove the
    staging directory (the interrupt may land before its ``try`` is entered or inside the
    ``rmtree`` of its ``finally``). The frames and summary are never touched."""
    out = Path(out)
    pics = out / "pictures"
    for old in sorted(out.glob(".pictures-old-*")):
        if not pics.exists() and old.is_dir():
            old.rename(pics)
        else:
            shutil.rmtree(old, ignore_errors=True)
    for stage in out.glob(".render-*"):
        if stage.is_dir() and not stage.is_symlink():
            shutil.rmtree(stage, ignore_errors=True)  # its frames link is removed, not followed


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


