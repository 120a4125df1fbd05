"""Host-side invariant checks of a Tissue (called by tests after every topology change)."""

from __future__ import annotations

import numpy as np

from .tissue import Tissue, TissueError, derive_topology


def _segments_cross(a, b, c, d) -> bool:
    """Proper crossing of segments ab and cd (shared endpoints are not crossings)."""

    def orient(p, q, r):
        return (q[0] - p[0]) * (r[1] - p[1]) - (q[1] - p[1]) * (r[0] - p[0])

    o1, o2 = orient(a, b, c), orient(a, b, d)
    o3, o4 = orient(c, d, a), orient(c, d, b)
    return (o1 * o2 < 0) and (o3 * o4 < 0)


def polygon_self_intersections(p: np.ndarray) -> list:
    """Pairs (i, j) of non-adjacent edges of the closed polygon ``p (k, 2)`` that cross."""
    k = len(p)
    a = p
    b = np.roll(p, -1, axis=0)
    # Vectorised all-pairs orientation test.
    def orient(P, Q, R):
        return (Q[..., 0] - P[..., 0]) * (R[..., 1] - P[..., 1]) - (Q[..., 1] - P[..., 1]) * (
            R[..., 0] - P[..., 0]
        )

    A, B = a[:, None], b[:, None]
    Cc, D = a[None, :], b[None, :]
    o1, o2 = orient(A, B, Cc), orient(A, B, D)
    o3, o4 = orient(Cc, D, A), orient(Cc, D, B)
    cross = (o1 * o2 < 0) & (o3 * o4 < 0)
    i, j = np.nonzero(np.triu(cross, 1))
    bad = [(int(x), int(y)) for x, y in zip(i, j) if (y - x) % k not in (1, k - 1)]
    return bad


def validate(t: Tissue) -> None:
    """Raise TissueError if any invariant of the tissue fails.

    Checks: array sizes agree; ring indices in range, no repeated node within a ring, at least 3
    nodes; finite positions; every directed element used once (internal elements shared by exactly
    two cells in opposite directions); the margin forms one closed outline; every cell has positive
    (CCW) area and is a simple polygon; the outline is simple; walls are consistent (every element
    maps to one wall whose cells are the element's two sides); per-cell arrays have length C,
    float ones are finite, ``wall_stiffness`` is >= 0.
    """
    N, C = t.n_nodes, t.n_cells
    if not np.all(np.isfinite(t.pos)):
        bad = np.nonzero(~np.isfinite(t.pos).all(axis=1))[0]
        raise TissueError(f"node {int(bad[0])} has a non-finite position {t.pos[bad[0]].tolist()}")
    for name, arr in (("node_fixed", t.node_fixed), ("node_sam", t.node_sam)):
        if len(arr) != N:
            raise TissueError(f"{name} has length {len(arr)}, expected {N} nodes")
    for name, arr in t.cell.items():
        if len(arr) != C:
            raise TissueError(f"cell field {name!r} has length {len(arr)}, expected {C} cells")
        if arr.dtype.kind == "f" and not np.all(np.isfinite(arr)):
            c = int(np.nonzero(~np.isfinite(arr))[0][0])
            raise TissueError(f"cell {c}: {name} is not finite")
    ws = t.cell.get("wall_stiffness")
    if ws is not None and np.any(ws < 0):  # a negative factor turns the springs into repellers
        c = int(np.nonzero(ws < 0)[0][0])
        raise TissueError(f"cell {c}: wall_stiffness must be >= 0, got {ws[c]:g}")
    if t.chem.shape[0] != C:
        raise TissueError(f"chem has {t.chem.shape[0]} rows, expected {C} cells")
    if not np.all(np.isfinite(t.chem)):
        c, k = np.argwhere(~np.isfinite(t.chem))[0]
        raise TissueError(f"cell {c}: chemical {t.chem_names[k]!r} is not finite")
    for c, r in enumerate(t.cells):
        if len(r) < 3:
            raise TissueError(f"cell {c} has {len(r)} nodes (at least 3 needed)")
        if min(r) < 0 or max(r) >= N:
            raise TissueError(f"cell {c} refers to a node outside 0..{N - 1}")
        if len(set(r)) != len(r):
            raise TissueError(f"cell {c} visits a node twice: {r}")
    used = np.zeros(N, bool)
    for r in t.cells:
        used[r] = True
    if not used.all():
        raise TissueError(f"node {int(np.nonzero(~used)[0][0])} belongs to no cell")

    wb = np.asarray(t.wall_break)
    if wb.shape != (N,) or wb.dtype != bool:
        raise TissueError(f"wall_break has shape {wb.shape} and dtype {wb.dtype}, expected "
                          f"({N},) bool")
    topo = derive_topology(t.cells, N, wb)  # raises on same-direction duplicates
    areas = t.areas()
    if np.any(areas <= 0):
        c = int(np.argmin(areas))
        raise TissueError(f"cell {c} has non-positive area {areas[c]:.6g} "
                          "(clockwise or degenerate)")
    # Simple polygons: all-pairs crossing test, vectorised over cells of equal ring length.
    lens = np.array([len(r) for r in t.cells])
    for k in np.unique(lens):
        cs = np.nonzero(lens == k)[0]
        rings = np.array([t.cells[c] for c in cs])
        a = t.pos[rings]  # (n, k, 2)
        b = np.roll(a, -1, axis=1)

        def orient(P, Q, R):
            return (Q[..., 0] - P[..., 0]) * (R[..., 1] - P[..., 1]) - (
                Q[..., 1] - P[..., 1]) * (R[..., 0] - P[..., 0])

        A, B = a[:, :, None], b[:, :, None]
        Cc, D = a[:, None, :], b[:, None, :]
        cross = (orient(A, B, Cc) * orient(A, B, D) < 0) & (orient(Cc, D, A) * orient(Cc, D, B) < 0)
        i, j = np.meshgrid(np.arange(k), np.arange(k), indexing="ij")
        nonadj = (j > i) & ((j - i) % k != 1) & ((j - i) % k != k - 1)
        hit = cross & nonadj
        if hit.any():
            n_, i_, j_ = np.argwhere(hit)[0]
            raise TissueError(f"cell {int(cs[n_])} is not a simple polygon: edges "
                              f"{(int(i_), int(j_))} cross")

    margin = topo.he_twin < 0
    n_margin = int(margin.sum())
    if C and len(topo.outline) != n_margin:
        raise TissueError(
            f"the margin does not form one closed outline ({len(topo.outline)} of {n_margin} "
            "margin elements chained)"
        )
    if len(topo.outline) != len(set(topo.outline.tolist())):
        raise TissueError("the outline visits a node twice (tissue pinched at a node)")
    if len(topo.outline) >= 3:
        op = t.pos[topo.outline]
        bad = polygon_self_intersections(op)
        if bad:
            i, j = bad[0]
            raise TissueError(
                f"the outline is not simple: elements at outline nodes {int(topo.outline[i])} and "
                f"{int(topo.outline[j])} cross"
            )
        oa = 0.5 * np.sum(op[:, 0] * np.roll(op[:, 1], -1) - np.roll(op[:, 0], -1) * op[:, 1])
        if not np.isclose(oa, areas.sum(), rtol=1e-6, atol=1e-9):
            raise TissueError(
                f"outline area {oa:.6g} differs from the sum of cell areas {areas.sum():.6g} "
                "(cells overlap or leave gaps)"
            )
    # Walls: each element's wall has the element's cell on the recorded side, its neighbour on
    # the other.
    wc = topo.wall_cells
    w = topo.he_wall
    if np.any(w < 0):
        raise TissueError("an element belongs to no wall")
    side_cell = wc[w, topo.he_side]
    other = wc[w, 1 - topo.he_side]
    if np.any(side_cell != topo.he_cell) or np.any(other != topo.he_nb):
        h = int(np.nonzero((side_cell != topo.he_cell) | (other != topo.he_nb))[0][0])
        raise TissueError("wall table inconsistent at element "
                          f"{topo.he_node[h]}->{topo.he_next[h]}")
    for k, v in t.wall_state.items():
        if np.shape(v) != (2, t.n_wall_chem):
            raise TissueError(f"wall {k}: transporter array has shape {np.shape(v)}")
        if not np.all(np.isfinite(v)):
            raise TissueError(f"wall {k}: transporter amounts are not finite")
