"""``jaxleaf convert``: LeafML <-> snapshot conversion, ParaView and CSV exports.

    jaxleaf convert IN [OUT] [--cells-csv FILE] [--walls-csv FILE] [--walls-vtu FILE]

Formats are chosen by extension:

- ``.xml``, ``.xml.gz``, ``.leafml`` (also ``.leafml.gz``): VirtualLeaf LeafML
  (:func:`jaxleaf.read_leafml` / :func:`jaxleaf.write_leafml`, gzip by the ``.gz`` suffix);
- ``.npz``: a jaxleaf snapshot (:func:`jaxleaf.read_snapshot` / :func:`jaxleaf.write_snapshot`);
- ``.vtu`` (output only): the cells as a VTK UnstructuredGrid for ParaView
  (:func:`jaxleaf.write_vtu`); ``--walls-vtu`` writes the walls (:func:`jaxleaf.write_wall_vtu`);
- ``.pvd`` (output only, from a run directory or a snapshot): a ParaView time series, one
  time step per snapshot of ``IN/frames`` (at the snapshot's ``time``), each with two parts,
  the cells (part 0) and the walls (part 1, with the transporters per side); the ``.vtu`` files
  go to a folder beside the ``.pvd`` named after it (``out.pvd`` -> ``out_vtu/000040_cells.vtu``,
  ``out_vtu/000040_walls.vtu``; so ``jaxleaf convert runs/demo runs/demo.pvd`` leaves the run
  folder alone). A folder that holds anything but such ``.vtu`` files is refused;
  one written before is replaced, as an existing output file is. Snapshot times that do not
  increase (a mechanics-only run from a LeafML file starts at the file's time, then counts
  steps) give a warning, and the step numbers are the series' times;
- ``--cells-csv`` / ``--walls-csv``: one row per cell / wall (:func:`jaxleaf.write_cell_csv`,
  :func:`jaxleaf.write_wall_csv`).

``IN`` may also be a run directory (its last snapshot, as ``jaxleaf info``). Every pair works,
LeafML -> LeafML and snapshot -> snapshot included. A LeafML -> LeafML conversion keeps the
file's ``<parameter>`` block; a snapshot stores no VirtualLeaf parameters, so LeafML -> snapshot
-> LeafML writes an empty one (the tissue itself round-trips exactly).

Errors: a file that cannot be read or a bad argument prints one line
``jaxleaf: error: FILE: message`` and exits with status 2, and *nothing* is written (the input is
read completely first; every output goes to a temporary file renamed into place at the end, so a
failure half-way leaves no partial file). Warnings of the readers (e.g. unknown VirtualLeaf
parameters) are printed as ``jaxleaf: warning: ...`` lines.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import warnings
from pathlib import Path

from ..errors import ConvertError as ConvertError
from .atomic import file_mode

LEAFML_SUFFIXES = (".xml", ".xml.gz", ".leafml", ".leafml.gz")
SNAPSHOT_SUFFIXES = (".npz",)
VTU_SUFFIXES = (".vtu",)
PVD_SUFFIXES = (".pvd",)


_MODE = file_mode()  # what open() would give a new file (mkstemp makes 0600)


def _err(msg: str, code: int = 2) -> int:
    sys.stderr.write(f"jaxleaf: error: {msg}\n")
    sys.stderr.flush()
    return code


def file_kind(path: Path) -> str | None:
    """``"leafml"``, ``"snapshot"``, ``"vtu"``, ``"pvd"`` or ``None`` by the file name's
    extension."""
    name = path.name.lower()
    for kind, suffixes in (("leafml", LEAFML_SUFFIXES), ("snapshot", SNAPSHOT_SUFFIXES),
                           ("vtu", VTU_SUFFIXES), ("pvd", PVD_SUFFIXES)):
        if any(name.endswith(s) for s in suffixes):
            return kind
    return None


def _sniff(path: Path) -> str | None:
    """Guess an input's kind from its first bytes (a file with an unusual name)."""
    try:
        with open(path, "rb") as f:
            head = f.read(64)
    except OSError:
        return None
    if head[:2] == b"PK":
        return "snapshot"
    if head[:2] == b"\x1f\x8b" or head.lstrip()[:1] == b"<":
        return "leafml"
    return None


def read_any(path: Path):
    """Read a LeafML file, a snapshot or a run directory's last snapshot.

    Returns ``(tissue, params, source)``: ``params`` is the LeafML ``<parameter>`` block (``{}``
    for snapshots), ``source`` the file actually read. Raises :class:`ConvertError`.
    """
    if path.is_dir():
        snaps = sorted((path / "frames").glob("*.npz"))
        if not snaps:
            raise ConvertError(f"{path}: a directory without snapshots in {path / 'frames'} "
                               "(give a .npz, .xml or .xml.gz file or a run directory)")
        path = snaps[-1]
    if not path.exists():
        raise ConvertError(f"{path}: no such file")
    kind = file_kind(path) or _sniff(path)
    if kind in ("vtu", "pvd"):
        raise ConvertError(f"{path}: .{kind} is an output format only (read .npz, .xml, "
                           ".xml.gz or a run directory)")
    if kind is None:
        raise ConvertError(f"{path}: unknown input format; use a LeafML file (.xml, .xml.gz) "
                           "or a jaxleaf snapshot (.npz)")
    try:
        if kind == "leafml":
            from .leafml import read_leafml

            tissue, params = read_leafml(path, with_params=True)
            return tissue, params, path
        from .snapshot import read_snapshot

        return read_snapshot(path), {}, path
    except ValueError as e:  # LeafMLError, SnapshotError: already "FILE: message"
        msg = str(e).splitlines()[0] if str(e) else type(e).__name__
        raise ConvertError(msg if msg.startswith(str(path)) else f"{path}: {msg}") from None


def _tmp_for(path: Path) -> Path:
    """A temporary file beside ``path`` with the same (compound) suffix, e.g. ``.xml.gz``."""
    suffix = "".join(path.suffixes[-2:]) if path.name.lower().endswith(".gz") else path.suffix
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=suffix, dir=path.parent)
    os.close(fd)
    return Path(tmp)


def _check_out(path: Path, what: str) -> None:
    if path.is_dir():
        raise ConvertError(f"{path}: is a directory; give a file name for {what}")
    if not path.parent.is_dir():
        raise ConvertError(f"{path}: directory {path.parent} does not exist")


def _series_sources(src: Path) -> list:
    """The snapshots a ``.pvd`` series is made of: a run directory's frames (step order), or
    the one snapshot / LeafML file given."""
    if src.is_dir():
        from ..scene.runner import list_frames

        frames = list_frames(src)
        if not frames:
            raise ConvertError(f"{src}: a directory without snapshots in {src / 'frames'} "
                               "(give a run directory or a .npz, .xml or .xml.gz file)")
        return frames
    return [src]


def _pvd_folder(dst: Path) -> Path:
    """The folder of a ``.pvd``'s ``.vtu`` files; refused if it holds anything else."""
    folder = dst.with_name(dst.stem + "_vtu")
    if folder.exists():
        if not folder.is_dir():
            raise ConvertError(f"{dst}: {folder} (the folder for its .vtu files) exists and is "
                               "not a directory; remove it or choose another name")
        other = [p.name for p in folder.iterdir() if not p.name.endswith(".vtu")]
        if other:
            raise ConvertError(f"{dst}: {folder} (the folder for its .vtu files) holds other "
                               f"files ({', '.join(sorted(other)[:3])}); remove them or choose "
                               "another name")
    return folder


def write_series(src: Path, dst: Path) -> list:
    """A ParaView time series of ``src`` (see the module docstring) at ``dst`` (``.pvd``).

    Everything is written into a hidden staging folder first; only then does it replace the
    ``.vtu`` folder (one rename) and the ``.pvd`` (atomically). Returns ``[dst, folder]``."""
    import shutil

    from . import export as _export
    from .atomic import atomic_write_text, public_mkdtemp

    folder = _pvd_folder(dst)
    sources = _series_sources(src)
    if len(sources) > 10:  # a second or more: say what is going on
        sys.stderr.write(f"converting {len(sources)} frames of {src} ...\n")
        sys.stderr.flush()
    tissues = []
    for p in sources:  # every input read completely before anything is written
        t, _, _ = read_any(p)
        tissues.append((p, t))
    times = [float(t.time) for _, t in tissues]
    if any(b <= a for a, b in zip(times, times[1:])):
        # e.g. snapshots gathered from several runs into one folder
        warnings.warn(f"{src}: snapshot times are not increasing ({', '.join(map(repr, times[:4]))}"
                      f"{', ...' if len(times) > 4 else ''}); the series uses the step numbers "
                      "as its times")
        times = [float(t.step) for _, t in tissues]
    stage = public_mkdtemp(f".{folder.name}.", dst.parent)
    try:
        entries = []
        for (p, t), when in zip(tissues, times):
            stem = f"{t.step:06d}"
            cells, walls = stage / f"{stem}_cells.vtu", stage / f"{stem}_walls.vtu"
            try:
                _export.write_vtu(cells, t)
                _export.write_wall_vtu(walls, t)
            except (OSError, ValueError, TypeError) as e:
                msg = str(e).splitlines()[0] if str(e) else type(e).__name__
                raise ConvertError(f"{dst}: cannot write the frame of {p}: {msg}") from None
            for f in (cells, walls):
                os.chmod(f, _MODE)
            # referenced where they will be, relative to the .pvd
            entries += [(when, folder / cells.name), (when, folder / walls.name)]
        pvd_tmp = stage / "series.pvd"
        _export.write_pvd(pvd_tmp, entries, relative_to=dst.parent)
        old = None
        if folder.exists():
            old = dst.parent / f".{folder.name}.old-{os.getpid()}"
            folder.rename(old)
        stage.rename(folder)
        stage = folder / "series.pvd"
        atomic_write_text(dst, stage.read_text())
        stage.unlink()
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    finally:
        if stage.exists() and stage.is_dir() and stage != folder:
            shutil.rmtree(stage, ignore_errors=True)
    return [dst, folder]


def convert(src, dst=None, cells_csv=None, walls_csv=None, walls_vtu=None) -> list:
    """Convert ``src`` (LeafML, snapshot or run directory) to ``dst`` and the optional exports.

    Returns the paths written. Raises :class:`ConvertError` (nothing written) for bad input or
    output names; every output is written to a temporary file first and renamed into place only
    once all of them were written.
    """
    src = Path(src)
    jobs = []  # (path, writer)
    if dst is not None:
        dst = Path(dst)
        _check_out(dst, "the output")
        kind = file_kind(dst)
        if kind is None:
            raise ConvertError(f"{dst}: unknown output format {''.join(dst.suffixes) or '(none)'!r}"
                               "; use .npz, .xml, .xml.gz, .vtu or .pvd")
        if kind == "pvd":
            if cells_csv or walls_csv or walls_vtu:
                raise ConvertError(f"{dst}: a .pvd series is written alone (no --cells-csv, "
                                   "--walls-csv, --walls-vtu)")
            return write_series(src, dst)
        jobs.append((dst, kind))
    for p, kind, what in ((cells_csv, "cells_csv", "--cells-csv"),
                          (walls_csv, "walls_csv", "--walls-csv"),
                          (walls_vtu, "walls_vtu", "--walls-vtu")):
        if p is not None:
            p = Path(p)
            _check_out(p, what)
            if kind == "walls_vtu" and file_kind(p) != "vtu":
                raise ConvertError(f"{p}: --walls-vtu needs a .vtu file name")
            jobs.append((p, kind))
    if not jobs:
        raise ConvertError(f"{src}: nothing to write; give OUT (.npz, .xml, .xml.gz, .vtu) "
                           "and/or --cells-csv, --walls-csv, --walls-vtu")
    outs = [p.resolve() for p, _ in jobs]
    if len(set(outs)) != len(outs):
        raise ConvertError(f"{jobs[-1][0]}: the same file is given for two outputs")
    tissue, params, _ = read_any(src)

    from . import export as _export
    from . import leafml as _leafml
    from . import snapshot as _snapshot

    writers = {
        "leafml": lambda p: _leafml.write_leafml(p, tissue, params),
        "snapshot": lambda p: _snapshot.write_snapshot(p, tissue),
        "vtu": lambda p: _export.write_vtu(p, tissue),
        "cells_csv": lambda p: _export.write_cell_csv(p, tissue),
        "walls_csv": lambda p: _export.write_wall_csv(p, tissue),
        "walls_vtu": lambda p: _export.write_wall_vtu(p, tissue),
    }
    tmps = []
    try:
        for p, kind in jobs:
            tmp = _tmp_for(p)
            tmps.append(tmp)
            try:
                writers[kind](tmp)
            except (OSError, ValueError, TypeError) as e:
                msg = str(e).splitlines()[0] if str(e) else type(e).__name__
                raise ConvertError(f"{p}: cannot write: {msg}") from None
        for (p, _), tmp in zip(jobs, tmps):
            os.chmod(tmp, _MODE)
            os.replace(tmp, p)
    finally:
        for tmp in tmps:
            if tmp.exists():
                tmp.unlink()
    return [p for p, _ in jobs]


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="jaxleaf convert",
        description="Convert between VirtualLeaf LeafML (.xml, .xml.gz) and jaxleaf snapshots "
                    "(.npz), by extension; export cells to ParaView (.vtu) and tables to CSV.",
        epilog="examples: jaxleaf convert leaf.xml leaf.npz | jaxleaf convert runs/demo "
               "final.xml.gz | jaxleaf convert leaf.npz leaf.vtu --cells-csv cells.csv | "
               "jaxleaf convert runs/demo demo.pvd")
    p.add_argument("input", metavar="IN", help="LeafML .xml/.xml.gz, snapshot .npz, or a run "
                   "directory (its last snapshot)")
    p.add_argument("output", metavar="OUT", nargs="?",
                   help="output file: .npz, .xml, .xml.gz (gzip), .vtu (cells, for ParaView) "
                        "or .pvd (a ParaView time series of a run directory's frames)")
    p.add_argument("--cells-csv", metavar="FILE", help="also write one CSV row per cell")
    p.add_argument("--walls-csv", metavar="FILE", help="also write one CSV row per wall")
    p.add_argument("--walls-vtu", metavar="FILE", help="also write the walls as .vtu lines")
    p.add_argument("--quiet", "-q", action="store_true", help="print nothing on success")
    return p


def main(argv: list | None = None) -> int:
    """``jaxleaf convert`` entry point (see the module docstring); returns the exit status."""
    from ..precision import enable_x64

    enable_x64()  # a command runs in float64, as every scene's default dtype needs
    argv = list(sys.argv[1:] if argv is None else argv)
    p = _parser()
    try:
        a = p.parse_args(argv)
    except SystemExit as e:  # argparse printed usage (status 2) or help (0)
        return int(e.code or 0)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            written = convert(a.input, a.output, a.cells_csv, a.walls_csv, a.walls_vtu)
        except ConvertError as e:
            return _err(str(e))
    for w in caught:
        sys.stderr.write(f"jaxleaf: warning: {w.message}\n")
    if not a.quiet:
        for path in written:
            print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
