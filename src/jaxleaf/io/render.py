"""Pictures and movies of tissues (matplotlib's Agg canvas: no display, no pyplot state).

- :func:`render` draws one tissue: cells as polygons coloured by a quantity (a per-cell field, a
  chemical, ``area``, ``neighbours``, ``aspect_ratio``, ``cell_type``, ``margin``, ``none``),
  margin (outline) nodes marked as dots, as in the paper's figures, and optionally the wall-side
  amounts of a transporter (``walls_by="PIN"``): one thick line per wall element, drawn slightly
  inside the cell that owns that membrane side, width and colour by amount (the paper's PIN
  pictures, Figs. 4-5).
- :func:`render_run` re-renders every snapshot of a run directory to ``pictures/NNNNNN.png`` with
  common axis limits and a colour scale for the whole run or per frame (linear or log, capped
  by ``vmin``/``vmax``/a quantile, any matplotlib colour map), then :func:`write_movie` writes
  ``movie.gif`` (pillow) and ``movie.mp4`` when ``ffmpeg`` is on the PATH, and
  :func:`plot_growth` the growth curve ``growth.png`` from ``summary.csv``.
"""

from __future__ import annotations

import difflib
import shutil
import subprocess
from pathlib import Path

import numpy as np

from ..tissue.tissue import Tissue

#: Quantities every tissue can be coloured by (besides its cell fields and chemicals).
BUILTIN_QUANTITIES = ("area", "neighbours", "aspect_ratio", "margin", "none")
CATEGORICAL = ("cell_type", "margin")


def cell_quantities(tissue: Tissue, extra_names=()) -> list:
    return sorted(set(BUILTIN_QUANTITIES) | set(tissue.cell) | set(tissue.chem_names)
                  | set(extra_names))


def _case_match(name: str, allowed) -> str | None:
    """The one allowed name equal to ``name`` but for case (``PIN`` for ``pin``), else None."""
    same = [a for a in allowed if a.lower() == name.lower()]
    return same[0] if len(same) == 1 else None


def check_quantity(tissue: Tissue, name: str, kind: str = "cell", extra_names=()) -> None:
    """Raise ValueError (one line, with the allowed names) if ``name`` cannot be drawn.

    Wall chemicals match regardless of case (``PIN`` and ``pin``; see
    :func:`resolve_wall_name`); cell quantities exactly."""
    allowed = (cell_quantities(tissue, extra_names) if kind == "cell"
               else sorted(set(tissue.wall_chem_names) | set(extra_names)))
    if name in allowed or (kind == "wall" and _case_match(name, allowed)):
        return
    close = difflib.get_close_matches(name, allowed, n=1, cutoff=0.5)
    hint = f"did you mean {close[0]!r}? " if close else ""
    what = "cell quantity" if kind == "cell" else "wall chemical"
    raise ValueError(f"unknown {what} {name!r}; {hint}allowed: {', '.join(allowed) or '(none)'}")


def cell_values(tissue: Tissue, name: str) -> np.ndarray:
    """``(C,)`` values of a cell quantity (see :func:`cell_quantities`)."""
    check_quantity(tissue, name)
    if name == "area":
        return tissue.areas()
    if name == "none":
        return np.zeros(tissue.n_cells)
    if name in ("neighbours", "aspect_ratio", "margin"):
        from . import stats as _stats

        return {"neighbours": _stats.neighbour_counts, "aspect_ratio": _stats.aspect_ratios,
                "margin": _stats.margin_cells}[name](tissue).astype(float)
    if name in tissue.cell:
        return np.asarray(tissue.cell[name], float)
    return tissue.chem[:, tissue.chem_names.index(name)]


def resolve_wall_name(tissue: Tissue, name: str) -> str:
    """The tissue's name of wall chemical ``name``, matched regardless of case (the paper and
    VirtualLeaf write PIN, the models name it ``pin``); ValueError (one line) if none."""
    check_quantity(tissue, name, "wall")
    return name if name in tissue.wall_chem_names else _case_match(name, tissue.wall_chem_names)


def _wall_segments(tissue: Tissue, name: str):
    """Per half-edge: the element inset into its cell ``(M, 2, 2)``, its side's amount ``(M,)``."""
    topo = tissue.topology
    k = tissue.wall_chem_names.index(resolve_wall_name(tissue, name))
    amounts = tissue.wall_chem_array()[topo.he_wall, topo.he_side, k]
    a, b = tissue.pos[topo.he_node], tissue.pos[topo.he_next]
    cen = np.array([p.mean(axis=0) for p in tissue.polygons()])[topo.he_cell]
    areas = tissue.areas()
    inset = 0.06 * np.sqrt(np.median(areas)) if len(areas) else 0.0

    def pull(p):
        d = cen - p
        dist = np.linalg.norm(d, axis=1, keepdims=True)
        f = np.minimum(0.3, inset / np.maximum(dist, 1e-12))
        return p + f * d

    return np.stack([pull(a), pull(b)], axis=1), amounts


SCALES = ("linear", "log")
OVERLAYS = ("", "source_polar_file")


def _unknown_cmap(cmap: str, colormaps) -> None:
    close = difflib.get_close_matches(cmap, list(colormaps), n=1, cutoff=0.5)
    hint = f"did you mean {close[0]!r}? " if close else ""
    raise ValueError(f"unknown colour map {cmap!r}; {hint}allowed: a matplotlib colour map "
                     "name (viridis, magma, inferno, plasma, cividis, Greys, ...)")


def check_scale(cmap: str, scale: str = "linear", overlay: str = "", vmin=None,
                vmax=None) -> None:
    """Raise ValueError (one line, with what is allowed) for an unknown colour map, scale or
    overlay, or ends of the colour scale that cannot be (log with vmin <= 0, vmax < vmin)."""
    # The default map is matplotlib's own default (every version since 2.0): known without
    # importing matplotlib, ~0.2-0.4 s that a scene load (a screen worker's) need not spend.
    if cmap != "viridis":
        from matplotlib import colormaps

        if cmap not in colormaps:
            _unknown_cmap(cmap, colormaps)
    if scale not in SCALES:
        raise ValueError(f"unknown scale {scale!r}; allowed: {', '.join(SCALES)}")
    if overlay not in OVERLAYS:
        raise ValueError(f"unknown overlay {overlay!r}; allowed: '', source_polar_file")
    if scale == "log" and vmin is not None and not vmin > 0:
        raise ValueError(f"a log colour scale needs vmin > 0, got {vmin:g}")
    if vmin is not None and vmax is not None and vmax < vmin:
        raise ValueError(f"vmax ({vmax:g}) is below vmin ({vmin:g})")


def color_range(values: list, scale: str = "linear", vmin: float | None = None,
                vmax: float | None = None, quantile: float = 1.0) -> tuple:
    """``(lo, hi)`` of a colour scale over the ``(C,)`` value arrays in ``values`` (one frame,
    or every frame of a run).

    ``vmin``/``vmax`` fix an end; otherwise it is the smallest value and the ``quantile`` of the
    values (1: the largest; below 1 the scale is capped there and the cells above saturate, so
    that one source cell does not take the whole scale). On a log scale only positive values
    count. Raises ValueError when the range is empty or, on a log scale, not positive.
    """
    v = np.concatenate([np.asarray(x, float).ravel() for x in values]) if values else np.zeros(0)
    v = v[np.isfinite(v)]
    if scale == "log":
        v = v[v > 0]
    lo = float(vmin) if vmin is not None else (float(v.min()) if v.size else None)
    hi = float(vmax) if vmax is not None else (
        float(np.quantile(v, quantile)) if v.size else None)
    if lo is None or hi is None:
        lo = 1.0 if scale == "log" else 0.0 if lo is None else lo
        hi = lo + 1.0 if hi is None else hi
    if scale == "log" and not lo > 0:
        raise ValueError(f"a log colour scale needs vmin > 0, got {lo:g}")
    if hi < lo:
        raise ValueError(f"vmax ({hi:g}) is below vmin ({lo:g})")
    if not hi > lo:
        hi = lo * 10 if scale == "log" else lo + (abs(lo) or 1.0) * 1e-6
    return lo, hi


def _figure(figsize, dpi):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=figsize, dpi=dpi)
    FigureCanvasAgg(fig)
    return fig


def render(tissue: Tissue, color_by: str = "area", walls_by: str | None = None, path=None,
           ax=None, limits=None, vrange=None, wall_max=None, margin_nodes: bool = True,
           colorbar: bool = True, title: str | None = None, cmap: str = "viridis",
           figsize=(6.0, 6.0), dpi: int = 100, scale: str = "linear", overlay: str = ""):
    """Draw a tissue.

    Args:
        color_by: cell quantity (see :func:`cell_quantities`); ``cell_type``/``margin`` are
            drawn with a categorical palette.
        walls_by: a wall chemical name (transporter) to draw per membrane side, or ``None``.
        path: write a PNG there (and return the path) instead of returning the figure.
        ax: draw into an existing matplotlib Axes.
        limits: ``(xmin, xmax, ymin, ymax)``; default the tissue's bounding box plus 5 %.
        vrange: ``(vmin, vmax)`` of the colour scale (default the tissue's range; see
            :func:`color_range`); wall_max: amount drawn at full width.
        cmap: a matplotlib colour map name; scale: ``"linear"`` or ``"log"`` (cells whose
            value is not positive are drawn in grey: they have no place on a log scale).
        overlay: ``""`` or ``"source_polar_file"``: the longest polar PIN file from a cell
            with a source wall (:func:`jaxleaf.io.stats.source_polar_file`, Fig. 4's channel) as
            a white line through the cell centres.
    Returns:
        the matplotlib Figure, or ``path``.
    """
    from matplotlib import colormaps
    from matplotlib.collections import LineCollection, PolyCollection
    from matplotlib.colors import LogNorm, Normalize

    vals = cell_values(tissue, color_by)
    check_scale(cmap, scale, overlay)
    if walls_by:
        check_quantity(tissue, walls_by, "wall")
    fig = ax.figure if ax is not None else _figure(figsize, dpi)
    if ax is None:
        ax = fig.add_axes([0.02, 0.02, 0.8 if colorbar else 0.96, 0.9])
    polys = tissue.polygons()
    if color_by in CATEGORICAL:
        pal = colormaps["tab10"]
        faces = [pal(int(v) % 10) for v in vals]
        norm, cm = None, None
    elif color_by == "none":
        faces = ["#cfe8c0"] * len(polys)
        norm, cm = None, None
    else:
        lo, hi = vrange if vrange is not None else color_range([vals], scale)
        norm = LogNorm(lo, hi) if scale == "log" else Normalize(lo, hi)
        cm = colormaps[cmap]
        faces = cm(norm(np.clip(vals, lo, hi)))
        if scale == "log":
            faces[~(vals > 0)] = (0.75, 0.75, 0.75, 1.0)
    ax.add_collection(PolyCollection(polys, facecolors=faces, edgecolors="#202020",
                                     linewidths=0.5))
    if walls_by:
        seg, amt = _wall_segments(tissue, walls_by)
        top = wall_max if wall_max else (float(amt.max()) if amt.size and amt.max() > 0 else 1.0)
        frac = np.clip(amt / top, 0, 1)
        keep = frac > 1e-3
        ax.add_collection(LineCollection(seg[keep], linewidths=0.5 + 3.5 * frac[keep],
                                         colors=colormaps["Reds"](0.35 + 0.65 * frac[keep])))
    if overlay == "source_polar_file":
        from .stats import source_polar_file

        f = source_polar_file(tissue)
        if f:
            cen = np.array([tissue.pos[tissue.cells[c]].mean(axis=0) for c in f])
            ax.plot(cen[:, 0], cen[:, 1], color="white", lw=1.2, alpha=0.9, zorder=4)
    if margin_nodes:
        m = tissue.pos[tissue.topology.outline]
        ax.scatter(m[:, 0], m[:, 1], s=4, c="#c0392b", zorder=3, linewidths=0)
    if limits is None:
        limits = _bbox([tissue])
    ax.set_xlim(limits[0], limits[1])
    ax.set_ylim(limits[2], limits[3])
    ax.set_aspect("equal")
    ax.set_axis_off()
    if title is None:
        title = f"step {tissue.step}   {tissue.n_cells} cells   colour: {color_by}"
        if norm is not None and scale == "log":
            title += " (log)"
        if walls_by:
            title += f"   walls: {walls_by}"
    ax.set_title(title, fontsize=9)
    if colorbar and norm is not None:
        from matplotlib.cm import ScalarMappable

        cax = fig.add_axes([0.85, 0.1, 0.03, 0.75])
        fig.colorbar(ScalarMappable(norm=norm, cmap=cm), cax=cax, label=color_by)
    if path is not None:
        fig.savefig(path)
        return path
    return fig


def _bbox(tissues) -> tuple:
    lo = np.min([t.pos.min(axis=0) for t in tissues], axis=0)
    hi = np.max([t.pos.max(axis=0) for t in tissues], axis=0)
    c, half = (lo + hi) / 2, max(float(np.max(hi - lo)) / 2 * 1.05, 1.0)
    return (c[0] - half, c[0] + half, c[1] - half, c[1] + half)


def render_frames(tissues: list, out_dir, color_by: str = "area", walls_by: str | None = None,
                  dpi: int = 100, names=None, vmin: float | None = None,
                  vmax: float | None = None, vmax_quantile: float = 1.0, scale: str = "linear",
                  cmap: str = "viridis", per_frame: bool = False, overlay: str = "") -> list:
    """Render tissues to ``out_dir/NNNNNN.png`` (step numbers) with common limits.

    The colour scale (:func:`color_range` of ``vmin``, ``vmax``, ``vmax_quantile``, ``scale``)
    is one for the whole run, or each frame's own with ``per_frame`` (a pattern that fades or
    grows stays visible in every frame; colours then differ in meaning between frames)."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    if not tissues:
        return []
    check_scale(cmap, scale, overlay)
    limits = _bbox(tissues)
    ranges = [None] * len(tissues)
    if color_by not in CATEGORICAL and color_by != "none":
        vals = [cell_values(t, color_by) for t in tissues]
        if per_frame:
            ranges = [color_range([v], scale, vmin, vmax, vmax_quantile) for v in vals]
        else:
            ranges = [color_range(vals, scale, vmin, vmax, vmax_quantile)] * len(tissues)
    wall_max = None
    if walls_by:
        mx = [float(_wall_segments(t, walls_by)[1].max(initial=0.0)) for t in tissues]
        wall_max = max(mx) or None
    paths = []
    for i, t in enumerate(tissues):
        name = names[i] if names is not None else f"{t.step:06d}.png"
        paths.append(render(t, color_by, walls_by, path=out_dir / name, limits=limits,
                            vrange=ranges[i], wall_max=wall_max, dpi=dpi, cmap=cmap,
                            scale=scale, overlay=overlay))
    return paths


def write_movie(pngs: list, out_base, fps: int = 10) -> list:
    """``out_base.gif`` from the PNGs (pillow), plus ``out_base.mp4`` if ffmpeg is available."""
    if not pngs:
        return []
    from PIL import Image

    out_base = Path(out_base)
    frames = [Image.open(p).convert("RGB") for p in pngs]
    frames = [f.quantize(colors=255, method=Image.Quantize.MEDIANCUT) for f in frames]
    gif = out_base.with_suffix(".gif")
    tmp = gif.with_name("." + gif.name + ".tmp")
    frames[0].save(tmp, format="GIF", save_all=True, append_images=frames[1:],
                   duration=max(20, int(1000 / fps)), loop=0)
    tmp.replace(gif)
    out = [gif]
    ffmpeg = shutil.which("ffmpeg")
    if ffmpeg and len(pngs) > 1:
        mp4 = out_base.with_suffix(".mp4")
        listing = out_base.with_name(".movie_frames.txt")
        listing.write_text("".join(f"file '{Path(p).resolve()}'\nduration {1 / fps}\n"
                                   for p in pngs))
        r = subprocess.run([ffmpeg, "-y", "-loglevel", "error", "-f", "concat", "-safe", "0",
                            "-i", str(listing), "-vf", "scale=trunc(iw/2)*2:trunc(ih/2)*2",
                            "-pix_fmt", "yuv420p", str(mp4)], capture_output=True)
        listing.unlink(missing_ok=True)
        if r.returncode == 0:
            out.append(mp4)
    return out


#: Colour-scale options of :func:`render_run` (``[output]`` keys of a scene).
SCALE_OPTIONS = ("vmin", "vmax", "vmax_quantile", "scale", "cmap", "color_range", "overlay")


def render_run(run_dir, color_by: str | None = None, walls_by: str | None = None,
               fps: int | None = None, dpi: int | None = None, movie: bool = True,
               announce=None, **options):
    """Re-render a run directory's ``frames/*.npz`` to ``pictures/*.png`` and the movie.

    With a ``summary.csv`` the growth curve is drawn too (:func:`plot_growth`, ``run_dir /
    growth.png``, the last of the PNG paths returned). Defaults come from the run's
    ``scene.toml`` ``[output]`` section when present; ``options``
    (:data:`SCALE_OPTIONS`; ``None`` = the scene's) override its colour scale: ``vmin``,
    ``vmax``, ``vmax_quantile``, ``scale`` (linear, log), ``cmap``, ``color_range`` (``"run"``:
    one scale for every frame, ``"frame"``: each its own) and ``overlay``. Returns
    ``(png_paths, movie_paths)``. Raises ValueError (one line) for an unknown quantity or
    option, or a directory without snapshots. ``announce(n)`` is called once everything is
    checked, before the ``n`` pictures are drawn (so a caller can say what takes the time).
    """
    import tomllib

    from .snapshot import read_snapshot

    run_dir = Path(run_dir)
    out_cfg = {}
    scene = run_dir / "scene.toml"
    if scene.is_file():
        out_cfg = tomllib.loads(scene.read_text()).get("output", {})
    color_by = color_by or out_cfg.get("color_by", "area")
    walls_by = walls_by if walls_by is not None else (out_cfg.get("walls_by") or None)
    fps = fps or out_cfg.get("fps", 10)
    dpi = dpi or out_cfg.get("dpi", 100)
    unknown = set(options) - set(SCALE_OPTIONS)
    if unknown:
        raise TypeError(f"unknown render option(s) {sorted(unknown)}")
    opt = {k: options[k] if options.get(k) is not None else out_cfg.get(k)
           for k in SCALE_OPTIONS}
    if opt["color_range"] not in (None, "run", "frame"):
        raise ValueError(f"unknown colour range {opt['color_range']!r}; allowed: run, frame")
    snaps = sorted((run_dir / "frames").glob("*.npz"))
    if not snaps:
        raise ValueError(f"{run_dir}: no snapshots in {run_dir / 'frames'}")
    tissues = [read_snapshot(p) for p in snaps]
    check_quantity(tissues[-1], color_by)
    if walls_by:
        check_quantity(tissues[-1], walls_by, "wall")
    check_scale(opt["cmap"] or "viridis", opt["scale"] or "linear", opt["overlay"] or "",
                opt["vmin"], opt["vmax"])
    if announce is not None:
        announce(len(tissues))
    pic_dir = run_dir / "pictures"
    for old in pic_dir.glob("*.png") if pic_dir.is_dir() else ():
        old.unlink()
    pngs = render_frames(tissues, pic_dir, color_by, walls_by, dpi=dpi,
                         names=[p.with_suffix(".png").name for p in snaps], vmin=opt["vmin"],
                         vmax=opt["vmax"], vmax_quantile=opt["vmax_quantile"] or 1.0,
                         scale=opt["scale"] or "linear", cmap=opt["cmap"] or "viridis",
                         per_frame=opt["color_range"] == "frame", overlay=opt["overlay"] or "")
    movies = write_movie(pngs, run_dir / "movie", fps) if movie else []
    summary = run_dir / "summary.csv"
    if summary.is_file():  # the growth curve, beside the movie (pictures/ has one per frame)
        pngs.append(plot_growth(summary, run_dir / "growth.png", dpi=dpi))
    return pngs, movies


def read_summary(path) -> dict:
    """summary.csv as ``{column: (rows,) float array}`` (empty cells: NaN; text columns left
    out)."""
    import csv

    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    out = {}
    for k in (rows[0] if rows else {}):
        try:
            out[k] = np.array([float(r[k]) if r[k] not in ("", None) else np.nan for r in rows])
        except ValueError:
            continue
    return out


def plot_growth(summary, path, dpi: int = 100) -> Path:
    """The growth curve of a run: cells and tissue area against time (against the step when
    time is the step count, as in a mechanics-only run), from its ``summary.csv``.

    The tissue area is plotted at the rows that have it (``jaxleaf.scene.runner.tissue_totals``);
    a run written before that column existed gets the cell count alone."""
    h = read_summary(summary)
    if "step" not in h or not len(h["step"]):
        raise ValueError(f"{summary}: no rows to plot")
    x, xl = h["step"], "step"
    if "time" in h and not np.allclose(h["time"], h["step"], equal_nan=False):
        x, xl = h["time"], "time"
    fig = _figure((6.0, 3.2), dpi)
    ax = fig.add_axes([0.11, 0.16, 0.76, 0.74])
    ax.plot(x, h["cells"], color="#1f77b4", lw=1.5)
    ax.set_xlabel(xl)
    ax.set_ylabel("cells", color="#1f77b4")
    area = h.get("tissue_area")
    if area is not None and np.isfinite(area).any():
        ok = np.isfinite(area)
        ax2 = ax.twinx()
        ax2.plot(x[ok], area[ok], color="#d62728", lw=1.2, marker=".", ms=3)
        ax2.set_ylabel("tissue area", color="#d62728")
    ax.set_title(f"growth: {int(h['cells'][-1])} cells after step {int(h['step'][-1])}",
                 fontsize=9)
    fig.savefig(path)
    return Path(path)
