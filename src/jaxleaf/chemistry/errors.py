"""Chemistry failures: :class:`ChemistryError` (defined in :mod:`jaxleaf.errors`, re-exported
here) and the description of degenerate geometry.

A failed solve is never repaired: :meth:`jaxleaf.chemistry.solver.Chemistry.solve` raises
:class:`ChemistryError` with a message naming the step, the cells and the chemical (or the
degenerate cells and walls, :func:`_degenerate_geometry`).
"""

from __future__ import annotations

import numpy as np

from ..errors import ChemistryError as ChemistryError
from ..mechanics.geometry import cell_areas, wall_lengths
from ..tissue.packing import TissueState


def _degenerate_geometry(state: TissueState) -> str:
    """'' or a description of the live cells with area <= 0 and live walls of length <= 0."""
    cm = np.asarray(state.graph.cell_mask)
    a = np.asarray(cell_areas(state))
    wm = np.asarray(state.graph.wall_mask)
    ln = np.asarray(wall_lengths(state))
    C = cm.shape[0]
    out = []
    cells = np.nonzero(cm & ~(a > 0))[0]
    if cells.size:
        out.append(f"cells {cells[:10].tolist()} have non-positive area "
                   f"{[float(f'{x:.3g}') for x in a[cells[:10]]]}")
    walls = np.nonzero(wm & ~(ln > 0))[0]
    if walls.size:
        wc = np.asarray(state.graph.wall_cells)
        pairs = [(int(wc[w, 0]), int(wc[w, 1]) if wc[w, 1] < C else -1) for w in walls[:10]]
        out.append(f"walls {walls[:10].tolist()} (between cells {pairs}) have zero length")
    return "; ".join(out)


__all__ = ["ChemistryError"]
