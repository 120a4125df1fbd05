"""Colouring of the node conflict graph for checkerboard Metropolis sweeps (host side).

Two nodes conflict when they share a cell: the area term of that cell couples them, so they must
not move in the same batch. The outline is *not* treated as a cell (otherwise every margin node
would need its own colour). Colours persist across topology updates: division and yielding only
remove conflicts between existing nodes or add new nodes, so only new nodes need a colour. Each is
given the least-used colour free among its cell-mates (this keeps the classes balanced, which
matters because a sweep costs ``n_colours x largest class``).
"""

from __future__ import annotations

import numpy as np

from .tissue import Tissue


def _node_cells(tissue: Tissue):
    topo = tissue.topology
    order = np.argsort(topo.he_node, kind="stable")
    starts = np.searchsorted(topo.he_node[order], np.arange(tissue.n_nodes + 1))
    return topo.he_cell[order], starts


def assign_colours(tissue: Tissue) -> np.ndarray:
    """Give every uncoloured node (colour -1) a colour; returns the updated ``(N,)`` colours."""
    col = tissue.colour
    todo = np.nonzero(col < 0)[0]
    if todo.size == 0:
        return col
    cells_of, starts = _node_cells(tissue)
    rings = tissue.cells
    if todo.size > 0.5 * len(col):
        # Fresh colouring: largest degree (most conflicts) first.
        deg = np.zeros(len(col))
        for c, r in enumerate(rings):
            deg[r] += len(r)
        todo = todo[np.argsort(-deg[todo], kind="stable")]
    counts = np.bincount(col[col >= 0], minlength=max(int(col.max()) + 1, 1)).tolist()
    for v in todo.tolist():
        used = set()
        for c in cells_of[starts[v] : starts[v + 1]].tolist():
            for u in rings[c]:
                cu = col[u]
                if cu >= 0:
                    used.add(int(cu))
        free = [k for k in range(len(counts)) if k not in used]
        if free:
            k = min(free, key=lambda k: counts[k])
        else:
            k = len(counts)
            counts.append(0)
        col[v] = k
        counts[k] += 1
    tissue.colour = col
    return col


def colouring_conflicts(tissue: Tissue) -> list:
    """Pairs of distinct same-coloured nodes that share a cell (empty for a valid colouring)."""
    bad = []
    for c, r in enumerate(tissue.cells):
        cols = tissue.colour[r]
        if len(np.unique(cols)) != len(cols) or np.any(cols < 0):
            bad.append(c)
    return bad
