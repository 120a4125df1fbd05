"""``jaxleaf view RUN_DIR``: one self-contained HTML page to watch a run (VirtualLeaf's window).

    jaxleaf view RUN_DIR [--out FILE] [--color-by QUANTITY] [--walls-by CHEMICAL]

The page (default ``RUN_DIR/view.html``) needs no server and no network: the frames' data (node
positions, cell rings, every cell quantity and chemical, the wall transporters per membrane side)
are inlined as JSON, the drawing code as a small script (SVG, no library). It has a frame slider
(and play button), a colour-by menu over the cell quantities of
:func:`jaxleaf.io.render.cell_values` (area, neighbours, aspect_ratio, cell_type, margin, the cell
fields, the chemicals), a walls-by menu over the transporters (drawn as in the PNGs: one line per
membrane side, slightly inside its cell, width and colour by amount), a whole-run / per-frame colour
scale and a log scale, and the hovered cell's values. Numbers are stored with 6 significant digits
(positions with 4 decimals).

The page opened as ``view.html#selftest`` checks itself in the browser (used by the tests with
headless Chromium): it moves the slider to the last frame through the slider's own ``input``
event, hovers a cell, switches the colour-by menu, and writes what it saw into
``<pre id="selftest">`` as JSON.

Errors (no run directory, no frames, an unknown quantity) are one line ``jaxleaf: error: ...``
with exit status 2 and nothing written; the page is written atomically.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from .atomic import atomic_write_text

#: Cell quantities shown with a categorical palette (as in the PNGs).
CATEGORICAL = ("cell_type", "margin")


def _err(msg: str, code: int = 2) -> int:
    sys.stderr.write(f"jaxleaf: error: {msg}\n")
    sys.stderr.flush()
    return code


def _round(a, digits: int = 6) -> list:
    """Numbers with ``digits`` significant digits (JSON floats; inf/nan as None)."""
    a = np.asarray(a, float)
    out = []
    for v in a.ravel().tolist():
        out.append(float(f"{v:.{digits}g}") if np.isfinite(v) else None)
    return out


def frame_data(tissue) -> dict:
    """One frame for the page: ``nodes`` (flat x0, y0, x1, ... with 4 decimals), ``rings``
    (per cell its node indices), ``values`` (quantity -> (C,) list), ``walls`` (transporter ->
    ``{"seg": flat (M, 4) inset segments, "amt": (M,) amounts}``), ``step``, ``time``."""
    from .render import _wall_segments, cell_quantities, cell_values

    values = {q: _round(cell_values(tissue, q)) for q in cell_quantities(tissue) if q != "none"}
    walls = {}
    for name in tissue.wall_chem_names:
        seg, amt = _wall_segments(tissue, name)
        walls[name] = {"seg": np.round(seg.reshape(-1), 4).tolist(), "amt": _round(amt)}
    return {"step": int(tissue.step), "time": float(tissue.time), "n_cells": tissue.n_cells,
            "nodes": np.round(tissue.pos.reshape(-1), 4).tolist(),
            "rings": [[int(i) for i in r] for r in tissue.cells], "values": values,
            "walls": walls}


def _hex(rgba) -> str:
    return "#" + "".join(f"{int(round(255 * c)):02x}" for c in rgba[:3])


def _viridis(n: int = 64) -> list:
    """``n`` colours of matplotlib's viridis (the PNGs' default map), as ``#rrggbb``."""
    from matplotlib import colormaps

    return [_hex(colormaps["viridis"](i / (n - 1))) for i in range(n)]


def _tab10() -> list:
    """The categorical palette of the PNGs (cell_type, margin)."""
    from matplotlib import colormaps

    return [_hex(colormaps["tab10"](i)) for i in range(10)]


def page_data(run_dir, color_by: str | None = None, walls_by: str | None = None,
              announce=None) -> dict:
    """Everything the page shows, as a JSON-able dict (see :func:`frame_data`).

    Raises ValueError (one line) for a directory without frames or an unknown quantity (checked
    on the last frame before the others are read); ``announce(n)`` is called then, before the
    ``n`` frames are read."""
    import tomllib

    from ..scene.runner import list_frames
    from .render import check_quantity
    from .snapshot import read_snapshot

    run_dir = Path(run_dir)
    frames = list_frames(run_dir)
    if not frames:
        raise ValueError(f"{run_dir}: no snapshots in {run_dir / 'frames'}")
    out_cfg = {}
    if (run_dir / "scene.toml").is_file():
        out_cfg = tomllib.loads((run_dir / "scene.toml").read_text()).get("output", {})
    last = read_snapshot(frames[-1])
    color_by = color_by or out_cfg.get("color_by") or "area"
    walls_by = walls_by if walls_by is not None else (out_cfg.get("walls_by") or "")
    if color_by == "none":
        color_by = "area"
    check_quantity(last, color_by)
    if walls_by:
        from .render import resolve_wall_name

        walls_by = resolve_wall_name(last, walls_by)
    if announce is not None:
        announce(len(frames))
    data = [frame_data(read_snapshot(p)) for p in frames[:-1]] + [frame_data(last)]
    quantities = sorted(set().union(*(d["values"] for d in data)))
    wall_chems = sorted(set().union(*(d["walls"] for d in data)))
    return {"run": str(run_dir), "frames": data, "quantities": quantities,
            "categorical": [q for q in quantities if q in CATEGORICAL],
            "wall_chems": wall_chems, "color_by": color_by, "walls_by": walls_by,
            "viridis": _viridis(), "tab10": _tab10()}


#: The page: HTML, CSS and script in one file beside this module; ``__DATA__`` and ``__TITLE__``
#: are replaced.
TEMPLATE = Path(__file__).with_name("view.html")



def html(data: dict) -> str:
    """The page for :func:`page_data`'s dict (JSON inlined; ``</`` escaped for the script)."""
    blob = json.dumps(data, separators=(",", ":")).replace("</", "<\\/")
    title = Path(data["run"]).name
    from html import escape

    return TEMPLATE.read_text().replace("__TITLE__", escape(title)).replace("__DATA__", blob)


def write_view(run_dir, out=None, color_by: str | None = None,
               walls_by: str | None = None, announce=None) -> Path:
    """Write the page for ``run_dir`` to ``out`` (default ``run_dir/view.html``), atomically;
    ``announce(n)``: see :func:`page_data`."""
    run_dir = Path(run_dir)
    out = Path(out) if out is not None else run_dir / "view.html"
    if out.is_dir():
        raise ValueError(f"{out}: is a directory; give a file name for the page")
    if not out.parent.is_dir():
        raise ValueError(f"{out}: directory {out.parent} does not exist")
    text = html(page_data(run_dir, color_by, walls_by, announce))
    atomic_write_text(out, text)
    return out


def main(argv: list | None = None) -> int:
    """``jaxleaf view`` entry point (see the module docstring); returns the exit status."""
    p = argparse.ArgumentParser(
        prog="jaxleaf view", description="Write one self-contained HTML page (no server, no "
        "network) to watch a run: frame slider, colour by any cell quantity or chemical, wall "
        "transporters, the hovered cell's values.")
    p.add_argument("dir", metavar="RUN_DIR", help="run directory (with frames/*.npz)")
    p.add_argument("--out", help="the page (default RUN_DIR/view.html)")
    p.add_argument("--color-by", help="the quantity shown first (default: output.color_by)")
    p.add_argument("--walls-by", help="the transporter shown first (default: output.walls_by)")
    try:
        a = p.parse_args(list(sys.argv[1:] if argv is None else argv))
    except SystemExit as e:
        return int(e.code or 0)
    d = Path(a.dir)
    if not d.is_dir():
        return _err(f"{d}: no such run directory")
    def announce(n):  # reading many frames takes a while: say so
        sys.stderr.write(f"reading {n} frames of {d} ...\n")
        sys.stderr.flush()

    try:
        out = write_view(d, a.out, a.color_by, a.walls_by, announce=announce)
    except ValueError as e:  # SnapshotError, unknown quantity, bad --out
        msg = str(e)
        return _err(msg if msg.startswith(str(d)) or msg.startswith(str(a.out)) else f"{d}: {msg}")
    size = out.stat().st_size
    print(f"view:     {out} ({size / 1e6:.1f} MB; open it in a browser, no server needed)")
    return 0
