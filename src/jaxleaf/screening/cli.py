"""``jaxleaf screen SCREEN.toml --out DIR [--set section.key=value ...] [--scheduler ADDR|local:N]
[--batch-size N] [--no-export-cache]``.

Runs a parameter screen (:mod:`jaxleaf.screening`); rerunning into the same ``--out`` resumes.
Bad input prints ``jaxleaf: error: FILE: KEY: message`` and exits 2; a screen whose members all
fail exits 1; Ctrl-C exits 130 with one line saying how many members are kept (a rerun of the
same command continues).

``--no-export-cache`` runs the jitted grow loops instead of their stored ``jax.export`` modules
(:mod:`jaxleaf.mechanics.export_cache`) by setting ``JAXLEAF_EXPORT=0`` for this process and the
local workers it starts (a remote Dask cluster's workers need it in their own environment).
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path


def _err(msg: str, code: int = 2) -> int:
    sys.stderr.write(f"jaxleaf: error: {msg}\n")
    sys.stderr.flush()
    return code


def main(argv: list | None = None) -> int:
    from ..precision import enable_x64

    enable_x64()  # a command runs in float64, as every scene's default dtype needs
    p = argparse.ArgumentParser(prog="jaxleaf screen",
                                description="Run a scene over a sample of parameters and seeds.")
    p.add_argument("screen", help="screen file (configs/screen_*.toml)")
    p.add_argument("--out", help="output directory (default runs/<screen name>); resumable")
    p.add_argument("--scheduler", help="Dask scheduler address (tcp://HOST:PORT), or local:N "
                   "for N worker processes on 127.0.0.1, pinned one per core")
    p.add_argument("--set", dest="sets", action="append", default=[],
                   metavar="SECTION.KEY=VALUE", help="override a scene key for every member "
                   "(after the file's [set]; value parsed as TOML); repeatable")
    p.add_argument("--batch-size", type=int,
                   help="override screen.batch_size (members per batch). Neither given: 32, "
                        "and with --scheduler at most ceil(members / workers), so that every "
                        "worker gets a batch (the rows do not depend on it)")
    p.add_argument("--mode", choices=("auto", "vmap", "map"), help="override screen.mode")
    p.add_argument("--no-plot", action="store_true", help="skip plot.png")
    p.add_argument("--quiet", "-q", action="store_true", help="no progress output")
    p.add_argument("--no-export-cache", action="store_true",
                   help="trace and compile the grow loops instead of calling their stored "
                        "exported modules (sets JAXLEAF_EXPORT=0)")
    try:
        a = p.parse_args(list(sys.argv[1:] if argv is None else argv))
    except SystemExit as e:
        return int(e.code or 0)
    from .devices import local_workers, use_host_devices
    from .run import screen
    from .spec import ScreenError, load_screen

    if a.scheduler is None:
        # Batches run here: one XLA CPU device per core, each mapping over its share of the
        # members (before anything starts JAX's backends; Dask workers are not given this).
        use_host_devices()
    else:
        try:
            local_workers(a.scheduler)
        except ValueError as e:
            return _err(str(e))
    if a.no_export_cache:
        # in the environment: local Dask workers started below inherit it
        os.environ["JAXLEAF_EXPORT"] = "0"
    from ..mechanics.export_cache import enabled

    try:
        enabled()
    except ValueError as e:  # a bad JAXLEAF_EXPORT value: one line, before any work
        return _err(str(e))
    ov = {}
    if a.batch_size is not None:
        ov["batch_size"] = a.batch_size
    if a.mode is not None:
        ov["mode"] = a.mode
    out = Path(a.out) if a.out else Path("runs") / Path(a.screen).stem
    try:
        spec = load_screen(a.screen, sets=a.sets, **ov)
    except ScreenError as e:
        return _err(str(e))
    from ..cli.main import enable_compilation_cache

    enable_compilation_cache()
    try:
        res = screen(spec, out=out, scheduler=a.scheduler, progress=not a.quiet,
                     plot=not a.no_plot)
    except ScreenError as e:
        return _err(str(e))
    except KeyboardInterrupt:
        n = len(list((out / "members").glob("*.json"))) if (out / "members").is_dir() else 0
        sys.stderr.write(f"jaxleaf: interrupted; {n} finished member(s) kept in {out / 'members'}"
                         f"; rerun the same command to continue\n")
        return 130
    except (OSError, ValueError) as e:  # e.g. an unreachable scheduler
        return _err(f"{a.screen}: screen failed: {e}", 1)
    n_ok = sum(r["status"] == "ok" for r in res.rows)
    print(f"members:  {len(res.rows)} ({res.ran} run, {res.skipped} already done, {n_ok} ok)")
    for t in res.table:
        print(f"table:    {t}")
    if res.plot:
        print(f"plot:     {res.plot}")
    return 0 if n_ok or not res.rows else 1
