"""Regenerate every README picture in docs/images/ (small versions of the paper's figures).

    .venv/bin/python docs/make_figures.py            # all of them (~10 minutes on 2 cores)
    .venv/bin/python docs/make_figures.py fig3 turing  # some of them
    .venv/bin/python docs/make_figures.py --cached     # redraw from runs/figures/*.npz

Each picture is the last state of a shipped scene (configs/*.toml) run with the overrides below:
cells coloured by the scene's ``output.color_by`` (a chemical where the model has one), membranes
drawn by PIN where the model has PIN, margin (outline) nodes marked as dots. A line per figure
with the cell count, the run time and the colour range is printed (and written to
docs/images/figures.txt), so the README can quote what each picture shows. The final tissues are
kept in runs/figures/NAME.npz (git-ignored), so ``--cached`` redraws without rerunning.

Where one or two source cells would take the whole colour scale (Fig. 3), the scale is capped
at a quantile of the cell values (said in the picture's title); cells above it saturate. Fig. 4
also draws its measured PIN channel, the longest polar file from a source-wall cell
(:func:`jaxleaf._stats.source_polar_file`, the file the Fig. 4 test checks), as a white line
through the cell centres.
"""

from __future__ import annotations

import sys
import time
import warnings
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
OUT = REPO / "docs" / "images"

CACHE = REPO / "runs" / "figures"
#: colour-scale cap (quantile of the cell values) for pictures dominated by a source cell
CAP = {"fig3_morphogen": 0.97}


#: picture name -> the jaxleaf._stats function giving the cells to draw as a line over it
FILES = {"fig4_venation": "source_polar_file"}
#: picture name -> (scene, overrides, title)
FIGURES = {
    "fig2a_stiff_margin": ("fig2a_stiff_margin", ["run.max_cells=200"],
                           "Fig. 2A: stiff margin, round"),
    "fig2b_soft_margin": ("fig2b_soft_margin", ["run.max_cells=200"],
                          "Fig. 2B: soft margin, bulging"),
    "fig2c_elongation": ("fig2c_elongation", ["run.max_cells=200"],
                         "Fig. 2C: cell length constraint"),
    "fig3_morphogen": ("fig3_morphogen", [], "Fig. 3: tip morphogen, three zones"),
    "fig4_venation": ("fig4_venation", [],
                      "Fig. 4: a travelling auxin peak leaves a PIN channel"),
    "fig5_auxin_growth": ("fig5_auxin_growth", [], "Fig. 5: auxin-driven growth, PIN (red)"),
    "meinhardt": ("meinhardt", [], "Meinhardt: Y (vessel differentiation)"),
    "turing": ("turing", [], "Turing: activator A, 50x50 grid"),
}


def make(name: str, dpi: int = 80, cached: bool = False) -> str:
    from jaxleaf import _stats, load_scene, read_snapshot, run, write_snapshot
    from jaxleaf._render import cell_values, render

    scene_name, sets, title = FIGURES[name]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # unknown VirtualLeaf parameters in leaf files
        scene = load_scene(REPO / "configs" / f"{scene_name}.toml", sets=sets)
    snap = CACHE / f"{name}.npz"
    t0 = time.perf_counter()
    if cached and snap.is_file():
        t, wall = read_snapshot(snap), float("nan")
    else:
        t = run(scene, out=None, progress=False).tissue
        wall = time.perf_counter() - t0
        CACHE.mkdir(parents=True, exist_ok=True)
        write_snapshot(snap, t)
    o = scene["output"]
    v = cell_values(t, o["color_by"])
    vrange, note = None, ""
    if name in CAP:
        vrange = (float(np.min(v)), float(np.quantile(v, CAP[name])))
        note = f", colour capped at {vrange[1]:.2g} (max {np.max(v):.2g})"
    OUT.mkdir(parents=True, exist_ok=True)
    path = OUT / f"{name}.png"
    fig = render(t, color_by=o["color_by"], walls_by=o["walls_by"] or None, vrange=vrange,
                 title=f"{title}\nstep {t.step}, {t.n_cells} cells{note}", figsize=(5.0, 5.0),
                 dpi=dpi)
    drawn = ""
    if name in FILES:
        f = getattr(_stats, FILES[name])(t)
        cen = np.array([t.pos[t.cells[c]].mean(axis=0) for c in f])
        fig.axes[0].plot(cen[:, 0], cen[:, 1], color="white", lw=1.2, alpha=0.9)
        drawn = f"; polar PIN file {len(f)} cells"
    fig.savefig(path, dpi=dpi)
    line = (f"{name}: {t.n_cells} cells after {t.step} steps in {wall:.0f} s; "
            f"{o['color_by']} {np.min(v):.3g}..{np.max(v):.3g}"
            + (f"; max {o['walls_by']} {t.wall_chem_array().max():.3g}" if o["walls_by"] else "")
            + f"; {path.stat().st_size // 1024} KB{drawn}")
    print(line, flush=True)
    return line


def main(argv: list[str]) -> int:
    cached = "--cached" in argv
    argv = [a for a in argv if a != "--cached"]
    names = argv or list(FIGURES)
    unknown = [n for n in names if not any(k.startswith(n) for k in FIGURES)]
    if unknown:
        print(f"unknown figure(s) {unknown}; choose from {', '.join(FIGURES)}", file=sys.stderr)
        return 2
    chosen = [k for k in FIGURES if any(k.startswith(n) for n in names)]
    lines = [make(n, cached=cached) for n in chosen]
    log = OUT / "figures.txt"
    old = {}
    if log.is_file():
        old = {ln.split(":")[0]: ln for ln in log.read_text().splitlines() if ":" in ln}
    for ln in lines:  # a redraw keeps the measured run time
        k = ln.split(":")[0]
        if " in nan s" in ln and k in old:
            ln = ln.replace(" in nan s", " in " + old[k].split(" in ")[1].split(" s;")[0] + " s")
        old[k] = ln
    log.write_text("".join(old[k] + "\n" for k in FIGURES if k in old))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
