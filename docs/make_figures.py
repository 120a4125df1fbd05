"""Regenerate every README picture in docs/images/ (small versions of the paper's figures).

    .venv/bin/python docs/make_figures.py            # all of them (~15 minutes on 2 cores)
    .venv/bin/python docs/make_figures.py fig3 turing  # some of them
    .venv/bin/python docs/make_figures.py --cached     # redraw from runs/figures/*.npz
    .venv/bin/python docs/make_figures.py --values fig2 fig4 fig5   # measured values only

Each picture is the last state of a shipped scene (configs/*.toml) run with the overrides below:
cells coloured by the scene's ``output.color_by`` (a chemical where the model has one), membranes
drawn by PIN where the model has PIN, margin (outline) nodes marked as dots. A line per figure
with the cell count, the run time and the colour range is printed (and written to
docs/images/figures.txt), so the README can quote what each picture shows. The final tissues are
kept in runs/figures/NAME.npz (git-ignored), so ``--cached`` redraws without rerunning.

``--values`` draws nothing: it measures the numbers the README quotes next to the pictures and
writes them to figures.txt as ``NAME.values:`` lines (replacing older ones), each with the commit
it ran on (``+`` when the working tree had changes):

- ``fig2``: the statistics of the Fig. 2A/B/C runs (the same scenes and overrides as their
  pictures): cells, convexity, isoperimetric ratio, mean aspect ratio.
- ``fig4``: Fig. 4's leaf with other chemistry: VirtualLeaf's Tutorial 5 model (``venation``,
  its tutorial5_init.xml parameters and rd_dt 10, VirtualLeaf's convention) to t = 4000, and the
  Fig. 4 model without AUX1 import (``aux1transport`` 0): the polar PIN file from a source cell
  and the margin cells' share of the auxin.
- ``fig5``: the picture's run (area / convex hull at its end), and the Fig. 5 scene with seeds
  1-5 while the cluster has 9-20 cells: the inner cells' auxin share over their cell share (mean
  over those steps), and the fraction of those steps in which an interior (non-margin) cell
  holds the auxin maximum.

Where one or two source cells would take the whole colour scale (Fig. 3), the scale is capped
at a quantile of the cell values (said in the picture's title); cells above it saturate. Fig. 4
also draws its measured PIN channel, the longest polar file from a source-wall cell
(:func:`jaxleaf.io.stats.source_polar_file`, the file the Fig. 4 test checks), as a white line
through the cell centres. Meinhardt's line adds the shape of its vessel cells
(:func:`jaxleaf.models.meinhardt.vessel_pattern`, what its slow test checks). LateralRoot's
line counts the founder lineage by the plugin's colours
(:func:`jaxleaf.models.lateral_root.lateral_root_colour`), CellTypes' the cells of each type;
the VirtualLeaf2021 tutorial scenes say what their plugin shows (:func:`_tutorial_note`).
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
#: a fixed colour range (the scene's output vmin, vmax) for pictures whose source cell would
#: take the whole scale: Infection's fungus holds ~100x the pathogen of the cells it infects
FIXED_RANGE = {"infection"}


#: picture name -> the jaxleaf.io.stats function giving the cells to draw as a line over it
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
    "meinhardt": ("meinhardt", [], "Meinhardt (VirtualLeaf's file): Y, vessel cells"),
    "turing": ("turing", [], "Turing: activator A, 50x50 grid"),
    "lateral_root": ("lateral_root", [], "LateralRoot (VirtualLeaf2021's file): c0"),
    "cell_types": ("cell_types", [], "CellTypes (VirtualLeaf2021's lateralRoot.xml)"),
    "tutorial0": ("tutorial0", [], "Tutorial0 (VirtualLeaf2021): nothing happens"),
    "tutorial1a": ("tutorial1a", [], "Tutorial1A (tutorial1_init.xml): growth, no division"),
    "tutorial1c": ("tutorial1c", ["run.max_cells=50"],
                   "Tutorial1C: ring-ordered wall stiffness, wall elements"),
    "tutorial1d": ("tutorial1d", ["run.max_cells=50"],
                   "Tutorial1D: growth, division; area"),
    "tutorial3": ("tutorial3", [], "Tutorial3 (tutorial3_init.xml): hormone"),
    "my_model": ("my_model", [], "MyModel, Bubbles (smalltissue.xml): area"),
    "infection": ("infection", [], "Infection (pathogen_infection.xml): pathogen"),
}


def make(name: str, dpi: int = 80, cached: bool = False) -> str:
    from jaxleaf import load_scene, read_snapshot, run, write_snapshot
    from jaxleaf.io import stats as _stats
    from jaxleaf.io.render import cell_values, render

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
    if name in FIXED_RANGE:
        vrange = (float(o["vmin"]), float(o["vmax"]))
        note = f", colour {vrange[0]:g}..{vrange[1]:g} (max {np.max(v):.3g})"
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
    if name == "meinhardt":
        from jaxleaf.models.meinhardt import vessel_pattern

        p = vessel_pattern(t)
        drawn = (f"; t = {t.time:g}; {p['vessels']} vessel cells (Y >= 0.5) in groups "
                 f"{p['components'][:4]}, diameter {p['diameter']} cells, {p['tips']} tips, "
                 f"interior {p['interior']:.2f}")
    if name == "lateral_root":
        from jaxleaf.models.lateral_root import lateral_root_colour

        k = np.bincount(lateral_root_colour(t), minlength=3)
        drawn = (f"; t = {t.time:g}; founder lineage {k[1] + k[2]} cells: {k[1]} active, "
                 f"{k[2]} stopped (c0 0.49)")
    if name == "cell_types":
        ty, n = np.unique(t.cell["cell_type"], return_counts=True)
        drawn = "; cell types " + ", ".join(f"{a}: {b}" for a, b in zip(ty, n))
    if name in ("lateral_root", "cell_types"):  # the wall-element mechanics at work
        drawn += (f"; {int(np.isfinite(t.element_arrays()[0]).sum())} wall elements with a "
                  "stiffness")
    drawn += _tutorial_note(name, t)
    fig.savefig(path, dpi=dpi)
    line = (f"{name}: {t.n_cells} cells after {t.step} steps in {wall:.0f} s; "
            f"{o['color_by']} {np.min(v):.3g}..{np.max(v):.3g}"
            + (f"; max {o['walls_by']} {t.wall_chem_array().max():.3g}" if o["walls_by"] else "")
            + f"; {path.stat().st_size // 1024} KB{drawn}")
    print(line, flush=True)
    return line


def _tutorial_note(name: str, t) -> str:
    """The figures.txt note of the VirtualLeaf2021 tutorial scenes (what each plugin shows)."""
    if name == "tutorial1c":
        s, b = t.element_arrays()
        return (f"; element stiffness {np.nanmin(s):.3g}..{np.nanmax(s):.3g}, "
                f"base lengths set on {np.isfinite(b).mean():.0%} of the elements")
    if name == "tutorial1d":
        from jaxleaf.models.tutorials import tutorial1d_colour

        k = np.bincount(tutorial1d_colour(t), minlength=2)
        return f"; SetCellColor: {k[1]} blue (area > 1.8 base areas), {k[0]} green"
    if name == "tutorial3":
        c = t.chem[:, 0]
        return f"; t = {t.time:g}; hormone total {c.sum():.4g}, median {np.median(c):.3g}"
    if name == "infection":
        from jaxleaf.models.infection import FUNGUS

        p = t.chem[:, 0]
        inf = (p > 0.05) & (t.cell["cell_type"] != FUNGUS)
        s, _ = t.element_arrays()
        return (f"; t = {t.time:g}; {int(inf.sum())} infected cells (pathogen > 0.05), "
                f"{int((t.cell['cell_type'] == FUNGUS).sum())} fungal; wall element stiffness "
                f"{np.nanmin(s):.3g}..{np.nanmax(s):.3g}")
    if name == "my_model":
        from jaxleaf.models.my_model import bubble_cell

        return (f"; growing cell {bubble_cell(t)}, largest area "
                f"{t.areas().max() / t.base_area:.2f} base areas")
    return ""


def _revision() -> str:
    import subprocess

    def git(*a):
        return subprocess.run(["git", *a], cwd=REPO, capture_output=True, text=True).stdout

    rev = git("rev-parse", "--short", "HEAD").strip() or "unknown"
    return rev + ("+" if git("status", "--porcelain", "--untracked-files=no").strip() else "")


def _load(scene, sets=()):
    from jaxleaf import load_scene

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # unknown VirtualLeaf parameters in leaf files
        if isinstance(scene, dict):
            return load_scene(scene, sets=list(sets))
        return load_scene(REPO / "configs" / f"{scene}.toml", sets=list(sets))


def values_fig2() -> list[str]:
    """Statistics of the Fig. 2 runs (the pictures' scenes and overrides)."""
    from jaxleaf import run, stats

    out = []
    for name in ("fig2a_stiff_margin", "fig2b_soft_margin", "fig2c_elongation"):
        scene_name, sets, _ = FIGURES[name]
        t0 = time.perf_counter()
        t = run(_load(scene_name, sets), out=None, progress=False).tissue
        st = stats(t)
        out.append(f"{name}.values: {st['cells']} cells after {st['step']} steps "
                   f"({time.perf_counter() - t0:.0f} s); convexity {st['convexity']:.3f}, "
                   f"isoperimetric ratio {st['isoperimetric_ratio']:.3f}, mean aspect ratio "
                   f"{st['mean_aspect_ratio']:.2f}")
    return out


def _fig4_measure(t):
    from jaxleaf.io.stats import margin_cells, source_polar_file

    f = source_polar_file(t)
    y = np.array([t.pos[r].mean(axis=0)[1] for r in t.cells])
    depth = (y.max() - y) / (y.max() - y.min())
    a = t.chem[:, 0]
    share = a[margin_cells(t)].sum() / a.sum() if a.sum() > 0 else float("nan")
    return (f"step {t.step} (t = {t.time:g}): polar PIN file {len(f)} cells from the source, "
            f"reaching depth {depth[f].max() if f else 0:.2f}; margin cells hold "
            f"{100 * share:.1f} % of the auxin")


def values_fig4() -> list[str]:
    """Fig. 4's leaf with VirtualLeaf's Tutorial 5 model, and the Fig. 4 model without AUX1."""
    leaf = str(REPO / "configs" / "leaves" / "tutorial3_init.xml.gz")
    variants = {
        "fig4_tutorial5": ({"model": "venation", "rd_dt": 10.0}, {}, (100, 400)),
        "fig4_no_aux1": ({"model": "leaf_venation", "rd_dt": 100.0},
                         dict(_load("fig4_venation")["model"], aux1transport=0.0),
                         (300, 600, 1500)),
    }
    out = []
    for name, (chem, model, at) in variants.items():
        scene = _load({"tissue": {"leafml": leaf}, "effects": {"enabled": ["chemistry"]},
                       "chemistry": dict(chem, convention="virtualleaf", max_steps=16384,
                                         initial_conditions=True),
                       "model": model, "run": {"steps": max(at), "seed": 1}})
        sim = scene.simulation()
        parts = []
        while sim.tissue.step < max(at):
            sim.step()
            if sim.tissue.step in at:
                parts.append(_fig4_measure(sim.tissue))
        out.append(f"{name}.values: " + "; ".join(parts))
    return out


def values_fig5(seeds=(1, 2, 3, 4, 5)) -> list[str]:
    """The Fig. 5 scene's early phase (9-20 cells) for several seeds."""
    from jaxleaf.io.stats import inner_share, margin_cells, radial_positions

    enrich, interior = [], []
    for seed in seeds:
        scene = _load("fig5_auxin_growth", [f"run.seed={seed}", "run.max_cells=21"])
        sim = scene.simulation()
        e, m = [], []
        while sim.tissue.n_cells <= 20 and sim.tissue.step < 3000:
            sim.step()
            t = sim.tissue
            mc = margin_cells(t)
            if not 8 < t.n_cells <= 20 or mc.all():
                continue
            c = t.chem[:, 0]
            share = inner_share(c, radial_positions(t, mc))
            if not np.isnan(share):
                e.append(share)
            m.append(not mc[np.argmax(c)])
        enrich.append(float(np.mean(e)))
        interior.append(float(np.mean(m)))
    n_int = sum(f >= 0.5 for f in interior)
    from jaxleaf import run, stats

    late = stats(run(_load(*FIGURES["fig5_auxin_growth"][:2]), out=None,
                     progress=False).tissue)
    return [f"fig5_auxin_growth.values: the picture's run (seed 1): {late['cells']} cells, "
            f"area / convex hull {late['convexity']:.3f}; seeds {list(seeds)} at 9-20 cells: "
            f"inner cells hold "
            f"{min(enrich):.2f}-{max(enrich):.2f}x their share of the auxin (per seed "
            f"{', '.join(f'{x:.2f}' for x in enrich)}); an interior cell holds the maximum in "
            f"{', '.join(f'{100 * x:.0f}' for x in interior)} % of the steps (at least half of "
            f"them for {n_int} of {len(seeds)} seeds)"]


VALUES = {"fig2": values_fig2, "fig4": values_fig4, "fig5": values_fig5}


def _write_lines(lines: list[str]) -> None:
    log = OUT / "figures.txt"
    old = {}
    if log.is_file():
        old = {ln.split(":")[0]: ln for ln in log.read_text().splitlines() if ":" in ln}
    for ln in lines:  # a redraw keeps the measured run time
        k = ln.split(":")[0]
        if " in nan s" in ln and k in old:
            ln = ln.replace(" in nan s", " in " + old[k].split(" in ")[1].split(" s;")[0] + " s")
        old[k] = ln
    order = [k for k in FIGURES if k in old] + sorted(k for k in old if k not in FIGURES)
    log.write_text("".join(old[k] + "\n" for k in order))


def main(argv: list[str]) -> int:
    import jaxleaf

    jaxleaf.enable_x64()  # the scenes run in float64, as `jaxleaf run` does
    if "--values" in argv:
        names = [a for a in argv if a != "--values"] or list(VALUES)
        unknown = [n for n in names if n not in VALUES]
        if unknown:
            print(f"unknown value set(s) {unknown}; choose from {', '.join(VALUES)}",
                  file=sys.stderr)
            return 2
        rev = _revision()
        lines = []
        for n in names:
            for ln in VALUES[n]():
                ln = f"{ln} [commit {rev}]"
                print(ln, flush=True)
                lines.append(ln)
        _write_lines(lines)
        return 0
    cached = "--cached" in argv
    argv = [a for a in argv if a != "--cached"]
    names = argv or list(FIGURES)
    unknown = [n for n in names if not any(k.startswith(n) for k in FIGURES)]
    if unknown:
        print(f"unknown figure(s) {unknown}; choose from {', '.join(FIGURES)}", file=sys.stderr)
        return 2
    chosen = [k for k in FIGURES if any(k.startswith(n) for n in names)]
    _write_lines([make(n, cached=cached) for n in chosen])
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
