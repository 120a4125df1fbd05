"""The ``jaxleaf`` command line.

    jaxleaf run SCENE [--out DIR] [--overwrite] [--set section.key=value ...] [--seed N] [--quiet]
    jaxleaf run --resume DIR [--set run.steps=N ...] [--quiet]
    jaxleaf render DIR [--color-by QUANTITY] [--walls-by CHEMICAL] [--fps N] [--dpi N]
                   [--scale linear|log] [--color-range run|frame] [--vmin X] [--vmax X]
                   [--vmax-quantile Q] [--cmap NAME] [--overlay source_polar_file]
    jaxleaf info SNAPSHOT|RUN_DIR|LEAFML
    jaxleaf view DIR [--out FILE]        (one HTML page to watch the run; jaxleaf.io.view)
    jaxleaf convert DIR out.pvd          (ParaView time series; jaxleaf.io.convert)

Bad input prints one line ``jaxleaf: error: <file>: <key>: <message>`` to stderr and exits with
status 2 (nothing written); so does an unreadable (corrupt, truncated) snapshot or a run directory
that cannot be resumed. An output directory that already holds a run is refused (exit 2) unless
``--overwrite`` is given. A failed run exits with 1, an interrupted one (Ctrl-C) with 130 after
writing a checkpoint; ``jaxleaf run --resume DIR`` continues it bit-identically.

:func:`main` handles, for every subcommand (those of :data:`EXTERNAL` included): Ctrl-C
(KeyboardInterrupt: one line ``jaxleaf: interrupted``, exit 130, no traceback) and a closed
standard output (``jaxleaf info ... | head``: BrokenPipeError; the rest of the output is dropped
quietly, exit 141 as for SIGPIPE).

More subcommands are plugged in by :data:`EXTERNAL`: ``name -> "module:function"``, imported only
when used; the function gets the remaining arguments (``list[str]``) and returns an exit status.
Adding a subcommand is one line there, e.g. ``"convert": "jaxleaf.io.convert:main"``.

The JAX persistent compilation cache is on by default (``~/.cache/jaxleaf/jax``, or
``$XDG_CACHE_HOME/jaxleaf/jax``), so a second run of a scene starts without recompiling; set
``JAXLEAF_CACHE_DIR`` to move it, or to the empty string to switch it off.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
from pathlib import Path

#: Subcommands implemented elsewhere: name -> "module:function(argv) -> int" (imported lazily).
EXTERNAL = {
    "convert": "jaxleaf.io.convert:main",
    "fit": "jaxleaf.fitting.cli:main",
    "screen": "jaxleaf.screening.cli:main",
    "view": "jaxleaf.io.view:main",
}
EXTERNAL_HELP = {
    "convert": "convert between LeafML and snapshots",
    "fit": "fit parameters to data",
    "screen": "parameter screens",
    "view": "one HTML page to watch a run (frame slider, colours, hover)",
}


def _err(msg: str, code: int = 2) -> int:
    sys.stderr.write(f"jaxleaf: error: {msg}\n")
    sys.stderr.flush()
    return code


def cache_dir() -> Path | None:
    """The persistent compilation cache directory (``None`` when switched off)."""
    env = os.environ.get("JAXLEAF_CACHE_DIR")
    if env is not None:
        return Path(env).expanduser() if env.strip() else None
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "jaxleaf" / "jax"


def enable_compilation_cache() -> Path | None:
    """Switch on JAX's persistent compilation cache (see the module docstring)."""
    d = cache_dir()
    if d is None:
        return None
    try:
        d.mkdir(parents=True, exist_ok=True)
    except OSError:
        return None  # read-only home etc.: run without a cache
    import jax

    jax.config.update("jax_compilation_cache_dir", str(d))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    try:
        jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    except AttributeError:  # older JAX
        pass
    return d


def version() -> str:
    """jaxleaf's version (the installed distribution's, else the package's)."""
    from importlib import metadata

    try:
        return metadata.version("jaxleaf")
    except metadata.PackageNotFoundError:
        from .. import __version__

        return __version__


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="jaxleaf", description="jaxleaf: VirtualLeaf plant-tissue simulations in JAX.",
        epilog="jaxleaf COMMAND --help shows the options of a command.",
    )
    p.add_argument("--version", action="version", version=f"jaxleaf {version()}")
    sub = p.add_subparsers(dest="cmd", metavar="COMMAND")
    r = sub.add_parser("run", help="run a scene file (or resume a run)",
                       description="Run a scene (TOML) file, or resume an interrupted run.")
    r.add_argument("scene", nargs="?", help="scene file (configs/*.toml)")
    r.add_argument("--resume", metavar="DIR",
                   help="continue the run in DIR from its last checkpoint (bit-identical to an "
                        "uninterrupted run); --set may change run.steps, run.max_cells, "
                        "run.save_every and output.*")
    r.add_argument("--out", help="output directory (default runs/<scene name>); one that "
                   "already holds a run is refused unless --overwrite")
    r.add_argument("--overwrite", action="store_true",
                   help="replace the run the output directory already holds")
    r.add_argument("--set", dest="sets", action="append", default=[], metavar="SECTION.KEY=VALUE",
                   help="override a scene key (value parsed as TOML, else a string); repeatable")
    r.add_argument("--seed", type=int, help="shorthand for --set run.seed=N")
    r.add_argument("--quiet", "-q", action="store_true", help="no progress output")
    r.add_argument("--no-pictures", action="store_true", help="skip pictures and movie")
    d = sub.add_parser("render", help="re-render pictures and movie of a run directory")
    d.add_argument("dir", help="run directory (with frames/*.npz)")
    d.add_argument("--color-by", help="cell quantity: area, cell_type, a chemical name, ...")
    d.add_argument("--walls-by", help="wall chemical drawn per membrane side (PIN or pin: "
                   "any case)")
    d.add_argument("--fps", type=int)
    d.add_argument("--dpi", type=int)
    d.add_argument("--no-movie", action="store_true")
    d.add_argument("--scale", choices=("linear", "log"), help="colour scale (default: the "
                   "scene's output.scale)")
    d.add_argument("--color-range", choices=("run", "frame"), help="one colour scale for the "
                   "whole run, or each frame its own")
    d.add_argument("--vmin", type=float, help="low end of the colour scale")
    d.add_argument("--vmax", type=float, help="high end of the colour scale")
    d.add_argument("--vmax-quantile", type=float, metavar="Q",
                   help="cap the scale at this quantile of the values (0 < Q <= 1)")
    d.add_argument("--cmap", help="a matplotlib colour map (viridis, magma, Greys, ...)")
    d.add_argument("--overlay", choices=("source_polar_file",),
                   help="draw Fig. 4's PIN channel (the polar file from a source wall)")
    i = sub.add_parser("info", help="counts and statistics of a snapshot")
    i.add_argument("path", help="snapshot .npz, run directory (its last frame) or LeafML .xml")
    for name, text in EXTERNAL_HELP.items():  # listed here, parsed by their own modules
        sub.add_parser(name, help=text, add_help=False)
    return p


def _print_result(res) -> None:
    print(f"output:   {res.out}")
    print(f"summary:  {res.out / 'summary.csv'}")
    print(f"frames:   {res.out / 'frames'} ({len(res.frames)} snapshots)")
    if res.pictures:
        print(f"pictures: {res.out / 'pictures'} ({len(res.pictures)} PNG)")
    for m in res.movies:
        print(f"movie:    {m}")
    if res.pictures and (res.out / "growth.png").is_file():
        print(f"growth:   {res.out / 'growth.png'}")


def _cmd_resume(a) -> int:
    from ..scene.runner import RenderInterrupted, ResumeError, resume
    from ..scene.scene import SceneError

    if a.scene or a.out or a.seed is not None or a.overwrite:
        what = "SCENE" if a.scene else ("--out" if a.out else (
            "--seed" if a.seed is not None else "--overwrite"))
        return _err(f"--resume {a.resume}: {what} cannot be given with --resume (the run "
                    "directory has its scene)")
    enable_compilation_cache()
    try:
        res = resume(a.resume, progress=not a.quiet, sets=list(a.sets),
                     render=False if a.no_pictures else None)
    except (ResumeError, SceneError) as e:
        return _err(str(e))
    except RenderInterrupted as e:
        return _render_interrupted(e)
    except KeyboardInterrupt:
        return _err(f"{a.resume}: interrupted; {_saved(Path(a.resume))}", 130)
    except (RuntimeError, ValueError) as e:  # SimulationError, TissueError: a failed run
        return _err(f"{a.resume}: run failed: {e}", 1)
    print(f"resumed:  from step {res.resumed_from} to step {res.tissue.step}")
    _print_result(res)
    return 130 if res.interrupted else 0


def _saved(out: Path) -> str:
    """What an interrupted run left in ``out``, and how to go on."""
    from ..scene.runner import holds_run, list_frames

    frames = list_frames(out) if holds_run(out) else []
    if not frames:
        return "nothing saved"
    return (f"checkpoint at step {int(frames[-1].stem)} in {out}; resume with: "
            f"jaxleaf run --resume {out}")


def _render_interrupted(e) -> int:
    if e.stopped:  # Ctrl-C twice: the run stopped with a checkpoint, then rendering stopped
        return _err(f"{e.out}: interrupted while rendering pictures; the run stopped with a "
                    f"checkpoint at step {e.step}; resume with: jaxleaf run --resume {e.out}",
                    130)
    return _err(f"{e.out}: interrupted while rendering pictures; the simulation is complete "
                f"(step {e.step}, frames in {e.out / 'frames'}); draw them with: jaxleaf render "
                f"{e.out}", 130)


def _cmd_run(a) -> int:
    from ..scene.runner import RenderInterrupted, run
    from ..scene.scene import SceneError

    if a.resume:
        return _cmd_resume(a)
    if not a.scene:
        return _err("run: give a SCENE file, or --resume DIR")
    from ..scene.scene import load_scene

    sets = list(a.sets) + ([f"run.seed={a.seed}"] if a.seed is not None else [])
    try:
        scene = load_scene(a.scene, sets=sets)
        out = Path(a.out) if a.out else Path("runs") / Path(a.scene).stem
        from ..scene.runner import prepare_out

        prepare_out(out, scene.path, overwrite=a.overwrite)
    except SceneError as e:
        return _err(str(e))
    enable_compilation_cache()
    try:
        res = run(scene, out=out, progress=not a.quiet,
                  render=False if a.no_pictures else None, overwrite=a.overwrite)
    except SceneError as e:
        return _err(str(e))
    except RenderInterrupted as e:
        return _render_interrupted(e)
    except KeyboardInterrupt:  # a second Ctrl-C: the last complete checkpoint stays
        return _err(f"{a.scene}: interrupted; {_saved(out)}", 130)
    except (RuntimeError, ValueError) as e:  # SimulationError, TissueError: a failed run
        return _err(f"{a.scene}: run failed: {e}", 1)
    _print_result(res)
    if res.interrupted:
        sys.stderr.write(f"jaxleaf: interrupted at step {res.tissue.step}; resume with: "
                         f"jaxleaf run --resume {out}\n")
    return 130 if res.interrupted else 0


def _cmd_render(a) -> int:
    from ..scene.runner import render_outputs

    d = Path(a.dir)
    if not d.is_dir():
        return _err(f"{d}: no such run directory")
    q = a.vmax_quantile
    if q is not None and not 0 < q <= 1:
        return _err(f"{d}: --vmax-quantile: must be > 0 and <= 1, got {q:g}")
    def announce(n):  # a few seconds per dozen pictures: say what is going on
        movie = "" if a.no_movie else " and the movie"
        sys.stderr.write(f"rendering {n} pictures{movie} into {d / 'pictures'} ...\n")
        sys.stderr.flush()

    try:
        pngs, movies = render_outputs(
            d, color_by=a.color_by, walls_by=a.walls_by, fps=a.fps, dpi=a.dpi,
            movie=not a.no_movie, announce=announce, vmin=a.vmin, vmax=a.vmax,
            vmax_quantile=q, scale=a.scale, cmap=a.cmap, color_range=a.color_range,
            overlay=a.overlay)
    except ValueError as e:
        msg = str(e)
        return _err(msg if msg.startswith(str(d)) else f"{d}: {msg}")
    except KeyboardInterrupt:  # the old pictures back, no staging directory left behind
        from ..scene.outputs import clean_interrupted_render

        clean_interrupted_render(d)
        raise
    growth = [p for p in pngs if p.name == "growth.png" and p.parent == d]
    frames = [p for p in pngs if p not in growth]
    print(f"pictures: {d / 'pictures'} ({len(frames)} PNG)")
    for m in movies:
        print(f"movie:    {m}")
    for g in growth:
        print(f"growth:   {g}")
    return 0


def _read_any(path: Path):
    if path.is_dir():
        snaps = sorted((path / "frames").glob("*.npz"))
        if not snaps:
            raise ValueError(f"{path}: no snapshots in {path / 'frames'}")
        path = snaps[-1]
    if not path.exists():
        raise ValueError(f"{path}: no such file")
    if path.name.lower().endswith((".xml", ".xml.gz", ".leafml", ".leafml.gz")):
        from ..io.leafml import read_leafml

        return path, read_leafml(path)
    from ..io.snapshot import read_snapshot

    return path, read_snapshot(path)


def _cmd_info(a) -> int:
    from ..io.stats import format_stats, stats

    try:
        path, t = _read_any(Path(a.path))
    except ValueError as e:  # SnapshotError, LeafMLError
        return _err(str(e))
    print(f"file                   {path}")
    print(f"chemicals              {', '.join(t.chem_names) or '-'}")
    print(f"wall chemicals         {', '.join(t.wall_chem_names) or '-'}")
    print(format_stats(stats(t)))
    return 0


def _external(name: str, argv: list) -> int:
    target = EXTERNAL[name]
    mod, _, fn = target.partition(":")
    try:
        m = importlib.import_module(mod)
    except ModuleNotFoundError as e:
        if e.name and mod.startswith(e.name):
            return _err(f"subcommand {name!r} is not available in this installation ({mod})")
        raise
    return int(getattr(m, fn)(argv) or 0)


def _dispatch(argv: list) -> int:
    if argv and argv[0] in EXTERNAL:
        return _external(argv[0], argv[1:])
    p = _parser()
    try:
        a = p.parse_args(argv)
    except SystemExit as e:  # argparse already printed the usage line (or --help, --version)
        return int(e.code or 0)
    if a.cmd is None:
        p.print_help()
        return 2
    return {"run": _cmd_run, "render": _cmd_render, "info": _cmd_info}[a.cmd](a)


def _stdout_closed() -> int:
    """stdout's reader went away (``| head``): drop the rest quietly, exit as SIGPIPE would."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())  # so the final flush at exit cannot fail again
        os.close(devnull)
    except (OSError, ValueError, AttributeError):
        pass
    return 141


def main(argv: list | None = None) -> int:
    """Entry point of the ``jaxleaf`` script; returns the exit status.

    Ctrl-C anywhere (also inside the subcommands of :data:`EXTERNAL`, which may say what they
    saved themselves) ends with one line and status 130; a closed stdout with status 141."""
    from ..precision import enable_x64

    enable_x64()  # a command runs in float64, as every scene's default dtype needs
    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        code = _dispatch(argv)
        sys.stdout.flush()  # a broken pipe shows here, not as a traceback at exit
        return code
    except BrokenPipeError:
        return _stdout_closed()
    except KeyboardInterrupt:
        try:
            sys.stdout.flush()
        except (BrokenPipeError, OSError, ValueError):
            _stdout_closed()
        sys.stderr.write("jaxleaf: interrupted\n")
        sys.stderr.flush()
        return 130


if __name__ == "__main__":
    sys.exit(main())
