"""VirtualLeaf2021's CellTypes plugin (``src/Models/CellTypes/CellTypes.cpp``, "Cell types"):
a model that only shows a tissue's cell types (its commit: "Added simple models to just
visualize the cell type").

It has no chemicals (``NChem`` 0), and its ``CellHouseKeeping``, ``OnDivide``,
``CellDynamics``, ``CelltoCellTransport`` and ``WallDynamics`` are all empty: nothing grows,
nothing divides, and **no cell ever changes type**; the types are the file's. ``SetCellColor``
gives types 0-9 fixed colours (:data:`CELL_TYPE_RGB`, 0-255 RGB); any other type is not set
there and keeps the caller's colour (:func:`cell_type_rgb` returns ``None`` for it).

Mechanics: the scene (``configs/cell_types.toml``) runs VirtualLeaf2021's wall elements, as its
file's ``compatibility_level`` asks; with no division no element ever gets a stiffness, so the
element mechanics move as the classic springs (tested). VirtualLeaf's own runs of the file
give no element a stiffness either (benchmarks/results/vl_cell_types.jsonl), but slide walls,
which jaxleaf does not (docs/wall_sliding.md).

Deliberate difference: jaxleaf's pictures colour ``cell_type`` with its own categorical
palette, not :data:`CELL_TYPE_RGB` (the renderer has no per-model palette).
"""

from __future__ import annotations

import numpy as np

from ._base import AbstractModel, set_chemicals

#: ``SetCellColor``'s ``color->setRgb(r, g, b, 255)`` for cell types 0..9
CELL_TYPE_RGB = (
    (255, 0, 0), (0, 255, 0), (0, 0, 255), (255, 255, 0), (255, 0, 255),
    (0, 255, 255), (255, 100, 0), (0, 255, 100), (100, 255, 0), (100, 0, 255),
)


class CellTypes(AbstractModel):
    name = "cell_types"

    def initial_conditions(self, tissue, seed: int = 0):
        """No chemicals (``NChem`` 0): a file's concentrations are dropped, types are kept."""
        set_chemicals(tissue, (), ())
        return tissue


def cell_type_rgb(cell_type: int):
    """``(r, g, b)`` of ``SetCellColor`` for a type in 0..9, ``None`` for any other type."""
    t = int(cell_type)
    return CELL_TYPE_RGB[t] if 0 <= t < len(CELL_TYPE_RGB) else None


def cell_type_colours(tissue) -> np.ndarray:
    """``(C, 3)`` uint8 RGB per cell (``SetCellColor``); types outside 0..9 get 0, 0, 0."""
    out = np.zeros((tissue.n_cells, 3), np.uint8)
    for i, t in enumerate(np.asarray(tissue.cell["cell_type"])):
        rgb = cell_type_rgb(t)
        if rgb is not None:
            out[i] = rgb
    return out
