"""Tissue statistics (host side, numpy): counts, neighbour numbers, shape of the outline.

Definitions
- Neighbours of a cell: the distinct cells it shares a wall with (cells meeting at a single node
  are not neighbours). Neighbour statistics use *interior* cells only (cells with no margin
  element), because margin cells have the outside as a neighbour.
- Convexity: tissue area / area of the convex hull of the outline (1 for a convex tissue; the
  paper's Fig. 2B bulging margin lowers it).
- Isoperimetric ratio: ``4 pi A / P^2`` of the outline polygon (1 for a disk).
- Polarity of a cell for a transporter (PIN): the neighbour its most loaded membrane faces;
  a polar file follows those from cell to cell (Fig. 4's channel).
- Aspect ratio of a cell: ``sqrt(lambda_max / lambda_min)`` of its central second-moment matrix
  (:func:`jaxleaf.tissue.tissue.polygon_moments`); 1 for a regular polygon, ``w / h`` for a
  rectangle.
"""

from __future__ import annotations

import numpy as np

from ..tissue.tissue import WALL_SOURCE, Tissue, polygon_moments


def _polygon_area(p: np.ndarray) -> float:
    q = np.roll(p, -1, axis=0)
    return 0.5 * float(np.sum(p[:, 0] * q[:, 1] - q[:, 0] * p[:, 1]))


def _perimeter(p: np.ndarray) -> float:
    return float(np.sum(np.linalg.norm(np.roll(p, -1, axis=0) - p, axis=1)))


def convex_hull(points: np.ndarray) -> np.ndarray:
    """Convex hull ``(h, 2)`` counter-clockwise (Andrew's monotone chain)."""
    pts = np.unique(np.asarray(points, float), axis=0)
    if len(pts) < 3:
        return pts
    pts = pts[np.lexsort((pts[:, 1], pts[:, 0]))]

    def half(seq):
        h = []
        for p in seq:
            while len(h) >= 2:
                a, b = h[-2], h[-1]
                if (b[0] - a[0]) * (p[1] - a[1]) - (b[1] - a[1]) * (p[0] - a[0]) > 0:
                    break
                h.pop()
            h.append(p)
        return h

    lower, upper = half(pts), half(pts[::-1])
    return np.array(lower[:-1] + upper[:-1])


def neighbour_counts(tissue: Tissue) -> np.ndarray:
    """``(C,)`` number of distinct neighbouring cells of each cell (the outside not counted)."""
    wc = tissue.topology.wall_cells
    inner = wc[(wc[:, 0] >= 0) & (wc[:, 1] >= 0)] if len(wc) else np.zeros((0, 2), int)
    pairs = np.unique(np.sort(inner, axis=1), axis=0) if len(inner) else inner
    return np.bincount(pairs.ravel(), minlength=tissue.n_cells)[: tissue.n_cells]


def cell_neighbours(tissue: Tissue) -> list:
    """``C`` sets: the cells sharing a wall with each cell (the outside not counted)."""
    nb = [set() for _ in range(tissue.n_cells)]
    for a, b in tissue.topology.wall_cells.tolist():
        if a >= 0 and b >= 0:
            nb[a].add(b)
            nb[b].add(a)
    return nb


def membrane_polarity(tissue: Tissue, chemical: int = 0):
    """Each cell's most loaded membrane for wall chemical ``chemical`` (e.g. PIN).

    Returns ``(towards, amount, total)``, all ``(C,)``: the cell on the other side of the cell's
    most loaded membrane (-1 for the outside, or for a cell with no membrane amount at all), the
    amount on that membrane, and the cell's total over all its membranes.
    """
    C = tissue.n_cells
    towards, amount, total = np.full(C, -1), np.zeros(C), np.zeros(C)
    if not tissue.wall_chem_names:
        return towards, amount, total
    w = tissue.wall_chem_array()[..., chemical]
    for wi, (c1, c2, _) in enumerate(tissue.topology.wall_keys):
        for side, cell, nb in ((0, c1, c2), (1, c2, c1)):
            if cell >= 0:
                total[cell] += w[wi, side]
                if w[wi, side] > amount[cell]:
                    amount[cell], towards[cell] = w[wi, side], nb
    return towards, amount, total


def _follow(towards: np.ndarray, start: int) -> list:
    path = [int(start)]
    while towards[path[-1]] >= 0 and towards[path[-1]] not in path:
        path.append(int(towards[path[-1]]))
    return path


def polar_file(tissue: Tissue, start: int, chemical: int = 0) -> list:
    """The file of cells from ``start`` in which each cell's most loaded membrane (see
    :func:`membrane_polarity`) faces the next: a transporter-polarised channel. Ends at the
    outside, at a cell with no membrane amount, or before revisiting a cell."""
    return _follow(membrane_polarity(tissue, chemical)[0], start)


def source_polar_file(tissue: Tissue, chemical: int = 0) -> list:
    """The longest :func:`polar_file` starting at a cell with an aux_source wall (Fig. 4's
    channel from the leaf tip); ``[]`` if the tissue has no source walls."""
    towards = membrane_polarity(tissue, chemical)[0]
    starts = sorted({k[0] for k, v in tissue.wall_type.items() if v == WALL_SOURCE})
    return max((_follow(towards, s) for s in starts), key=len, default=[])


def margin_cells(tissue: Tissue) -> np.ndarray:
    """``(C,)`` bool: the cell has at least one element on the outline."""
    topo = tissue.topology
    out = np.zeros(tissue.n_cells, bool)
    out[topo.he_cell[topo.he_twin < 0]] = True
    return out


def margin_depth(neighbours: list, margin: np.ndarray) -> np.ndarray:
    """``(C,)`` int: each cell's distance in cells from the outline, breadth first over
    ``neighbours`` (:func:`cell_neighbours`): 0 on the margin (``margin``, :func:`margin_cells`),
    -1 where no path leads."""
    depth = np.where(margin, 0, -1)
    front, k = list(np.nonzero(margin)[0]), 0
    while front:
        k += 1
        front = [j for i in front for j in neighbours[i] if depth[j] < 0]
        depth[front] = k
    return depth


def radial_positions(tissue: Tissue, margin: np.ndarray) -> np.ndarray:
    """``(C,)`` each cell's vertex-mean centre's distance from the area-weighted centre of
    those centres, over the margin cells' mean distance: 0 at the centre, ~1 at the outline
    (the Fig. 5 statistics' radius)."""
    cen = np.array([tissue.pos[r].mean(axis=0) for r in tissue.cells])
    a = tissue.areas()
    r = np.hypot(*(cen - (cen * a[:, None]).sum(0) / a.sum()).T)
    return r / r[margin].mean()


def inner_share(conc: np.ndarray, rn: np.ndarray, radius: float = 0.5) -> float:
    """The cells within ``radius`` (:func:`radial_positions` ``rn``): their share of ``conc``
    ``(C,)`` over their share of the cells (1: evenly spread, > 1: concentrated inside); NaN
    when no cell is inside."""
    inner = rn < radius
    return (conc[inner].sum() / conc.sum()) / inner.mean() if inner.any() else np.nan


def aspect_ratios(tissue: Tissue) -> np.ndarray:
    """``(C,)`` ``sqrt(lambda_max / lambda_min)`` of each cell's second-moment matrix."""
    out = np.empty(tissue.n_cells)
    for i, p in enumerate(tissue.polygons()):
        _, _, (mxx, mxy, myy) = polygon_moments(p)
        half, d = (mxx + myy) / 2, np.hypot((mxx - myy) / 2, mxy)
        lmax, lmin = half + d, half - d
        out[i] = np.sqrt(lmax / lmin) if lmin > 0 else np.inf
    return out


def stats(tissue: Tissue) -> dict:
    """Summary statistics of a tissue (plain Python numbers; see the module docstring).

    Keys: ``cells``, ``nodes``, ``interior_cells``, ``margin_cells``, ``mean_neighbours``
    (interior cells; NaN if none), ``neighbour_histogram`` (``{n: count}`` over interior cells),
    ``fraction_hexagons`` (interior cells with 6 neighbours), ``tissue_area``, ``perimeter``,
    ``convexity``, ``isoperimetric_ratio``, ``mean_cell_area``, ``cell_area_cv`` (population
    std / mean), ``mean_aspect_ratio``, ``step``, ``time``.
    """
    C = tissue.n_cells
    out = {"cells": C, "nodes": tissue.n_nodes, "step": int(tissue.step),
           "time": float(tissue.time)}
    if C == 0:
        return out
    nb = neighbour_counts(tissue)
    margin = margin_cells(tissue)
    interior = ~margin
    ni = nb[interior]
    hist = {int(k): int(v) for k, v in zip(*np.unique(ni, return_counts=True))}
    outline = tissue.pos[tissue.topology.outline]
    area = _polygon_area(outline)
    per = _perimeter(outline)
    hull = convex_hull(outline)
    hull_area = _polygon_area(hull) if len(hull) >= 3 else 0.0
    areas = tissue.areas()
    ar = aspect_ratios(tissue)
    out.update(
        interior_cells=int(interior.sum()),
        margin_cells=int(margin.sum()),
        mean_neighbours=float(ni.mean()) if ni.size else float("nan"),
        neighbour_histogram=hist,
        fraction_hexagons=float(np.mean(ni == 6)) if ni.size else float("nan"),
        tissue_area=area,
        perimeter=per,
        convexity=area / hull_area if hull_area > 0 else float("nan"),
        isoperimetric_ratio=4 * np.pi * area / per**2 if per > 0 else float("nan"),
        mean_cell_area=float(areas.mean()),
        cell_area_cv=float(areas.std() / areas.mean()) if areas.mean() else float("nan"),
        mean_aspect_ratio=float(np.mean(ar)),
    )
    return out


def format_stats(s: dict) -> str:
    """Human-readable lines for ``jaxleaf info``."""
    lines = []
    for k, v in s.items():
        if isinstance(v, dict):
            v = ", ".join(f"{n}: {c}" for n, c in v.items()) or "-"
        elif isinstance(v, float):
            v = f"{v:.6g}"
        lines.append(f"{k:22s} {v}")
    return "\n".join(lines)
