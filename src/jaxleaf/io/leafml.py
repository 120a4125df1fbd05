"""VirtualLeaf's LeafML files (XML, optionally gzip-compressed): read into a Tissue, write back.

The reader is :mod:`jaxleaf.io.leafml_read`, the writer :mod:`jaxleaf.io.leafml_write`; their
public names (and the helpers below) are importable from here.

What is read (see ../shared/MODEL.md, "VirtualLeaf's file format"):
- ``<nodes target_length>`` of ``<node x y fixed boundary sam>`` in index order. ``boundary`` is
  ignored (jaxleaf derives the outline from the rings); ``target_length`` is the edge rest length
  L_T, returned among the parameters as ``edge_rest_length``.
- ``<cells base_area nchem>`` of ``<cell index ...>`` with ordered ``<node n>`` refs, ``<wall w>``
  refs and ``<chem><val v/>...``; then ``<boundary_polygon index="-1">``, the outline (checked
  against the outline jaxleaf derives). Stored areas are ignored: geometry is recomputed.
- ``<walls>`` of ``<wall index c1 c2 n1 n2 length wall_type>`` with ``<transporters1/2>``.
- ``<parameter>`` of ``<par name val>`` / ``<par name><valarray><val v/>...``: see
  :func:`read_leafml` (``with_params``) and :func:`map_parameters`.

Conventions and fixes:
- Orientation: every real VirtualLeaf file checked (the 8 in ``virtualleaf-leaves/``) stores
  counter-clockwise rings (y up, positive signed area), as jaxleaf needs. A file whose rings are
  all clockwise (e.g. drawn in y-down image coordinates) has every ring and the boundary polygon
  reversed on reading (positions untouched), with a warning; mixed orientations are an error.
- Walls: jaxleaf derives them from the rings (``topology.wall_keys``), cut where the file's walls
  end. A VirtualLeaf wall is an object with its own end nodes (src/Library/wallbase.h
  ``WallBase``: ``n1``, ``n2``), built one per ``<wall>`` (``Mesh::XMLReadWalls``,
  src/GUI/qtxmlwrite.cpp), so two walls of one cell pair may meet at a node where the neighbour
  does not change (pathogen_infection.xml has walls 12 and 108 between cells 3 and 42 meeting at
  node 137; area_proof.xml gives each margin element of its lone cell its own wall). A file wall
  end inside a jaxleaf wall of the same cell pair becomes a wall break (``Tissue.wall_break``),
  so each file wall is one jaxleaf wall. Each VirtualLeaf wall is matched
  to the jaxleaf wall with the same cell pair and end nodes; its transporters go to
  ``tissue.wall_state[key]`` with side 0 = the key's first cell (VirtualLeaf's ``transporters1``
  belong to its ``c1``, so sides swap when its ``c1`` is the key's second cell) and its type to
  ``tissue.wall_type``. A file's ``n1``/``n2`` order is not relied on (files written by other
  tools use any order), except to tell apart two walls of a pair with the same two ends. The
  writer writes each jaxleaf wall as one VirtualLeaf wall, so breaks survive a round trip.
  A file wall from a node to itself (``n1 == n2``, length 0) holds no element: VirtualLeaf2021's
  wall sliding leaves one wherever it shortens a one-element wall (``CellWallCurve::removeSpike``,
  src/Library/cellwallcurve.cpp; docs/wall_sliding.md). It is left out with one warning, or
  refused when it carries non-zero transporters (they would be lost).
- Cell->wall refs are resolved by the wall's ``index`` attribute, never by position (VirtualLeaf
  reads them as positions; the writer here always writes ``index`` == position, so VirtualLeaf
  reads our files correctly either way). They are redundant with the rings: a ref to a missing wall
  is an error, a ref to a wall not bordering the cell only a warning.
- VirtualLeaf sizes transporter vectors by its model's ``nchem``; jaxleaf's ``n_wall_chem`` is the
  longest ``transporters`` list in the file (0 when they are all empty), names ``tr0, tr1, ...``
  unless given. Cell chemicals are ``c0, c1, ...`` unless given.
- Counts (``n`` attributes) are not trusted (lateralRoot.xml says ``walls n="568"`` and has 449).

Per-cell attributes kept in ``tissue.cell``: ``target_area``, ``target_length``,
``lambda_length`` (from ``lambda_celllength``), ``cell_type`` (int32), ``stiffness`` (float64),
``fixed``, ``pin_fixed``, ``dead``, ``source`` (int32 0/1), ``div_counter`` (int32),
``boundary_type`` (int32 index into :data:`BOUNDARY_TYPES`, VirtualLeaf's cell ``boundary``); any
other numeric or boolean attribute under its own name. ``area`` and ``at_boundary`` are derived.

Wall elements (VirtualLeaf2021): a cell's ``<node n stiffness base_length>`` holds the values of
the element from that node to the next node of the ring; they go to ``tissue.elements`` and are
written back the same way (``nan`` = unset). VirtualLeaf2021 itself does not read them back: its
``Cell::XMLRead`` (src/GUI/qtxmlwrite.cpp) applies a value only when it is NaN
(``if (std::isnan(tmp_stiffness[i]))``), so a loaded element is always unset there; jaxleaf reads
the values. :func:`mechanics_terms` maps ``compatibility_level`` to jaxleaf's energy effects;
:func:`asks_for_wall_sliding` tells whether it asks for VirtualLeaf2021's wall sliding, which
jaxleaf does not have (docs/wall_sliding.md).
"""

from __future__ import annotations

import warnings

import numpy as np

from ..tissue.tissue import Tissue
from ._leafml_common import (  # noqa: F401 (public names of this module, and _fmt for tests)
    _INT_PARAMETERS,
    BOUNDARY_TYPES,
    KNOWN_PARAMETERS,
    LeafMLError,
    _fmt,
)
from .leafml_read import read_leafml as read_leafml
from .leafml_read import read_leafml_parameters as read_leafml_parameters
from .leafml_write import write_leafml as write_leafml


def map_parameters(params: dict, source=None, warn: bool = True):
    """Split a parameter dict into names jaxleaf knows and the rest.

    Returns ``(known, unknown)``: ``known`` maps jaxleaf names (VirtualLeaf's names, e.g. ``T``,
    ``lambda_length``, ``mc_stepsize``, ``D`` (a list, one per chemical), ``rd_dt``,
    ``edge_rest_length``) to values; ``unknown`` is the sorted list of other names. With ``warn``,
    unknown names are reported in one warning (naming ``source``, e.g. the file), never fatal.
    """
    known = {k: v for k, v in params.items() if k in KNOWN_PARAMETERS}
    unknown = sorted(k for k in params if k not in KNOWN_PARAMETERS)
    if unknown and warn:
        where = f"{source}: " if source is not None else ""
        warnings.warn(f"{where}unknown VirtualLeaf parameters ignored: {', '.join(unknown)}",
                      stacklevel=2)
    return known, unknown


#: VirtualLeaf2021's ``compatibility_level`` bit that switches on its wall-element mechanics
#: (src/GUI/mesh.h ``WALL_STIFFNESS_HAMILTONIAN``); its default is 0xFFFF
#: (src/Library/parameter.cpp), so a file without the parameter asks for it.
WALL_STIFFNESS_HAMILTONIAN = 1

#: VirtualLeaf2021's ``compatibility_level`` when a file does not set it: 0xFFFF, set in
#: ``Parameter::Parameter`` (src/Library/parameter.cpp: ``compatibility_level = 0xFFFF``) and
#: kept by ``Parameter::AssignValToPar``, which assigns only the ``<par>`` names a file has
#: (``if (!strcmp(namec, "compatibility_level")) compatibility_level = ...toInt(valc)``).
DEFAULT_COMPATIBILITY_LEVEL = 0xFFFF


def compatibility_level(params: dict) -> int:
    """A VirtualLeaf file's ``compatibility_level`` (its ``<par>``), else VirtualLeaf2021's
    default :data:`DEFAULT_COMPATIBILITY_LEVEL`."""
    return int(params.get("compatibility_level", DEFAULT_COMPATIBILITY_LEVEL))

#: VirtualLeaf2021's wall sliding switch (src/GUI/mesh.h ``WALL_SLIDING``): a mask, not a bit.
#: ``Mesh::activateWallReconfigurationing`` tests ``compatibility_level & 3``, so levels 1, 2, 3
#: and the default 0xFFFF all slide walls (``Mesh::ReconfigurationWallElements``, called in
#: ``TIMESTEP`` of src/GUI/VirtualLeaf.cpp); only levels with neither of the two low bits (0, 4,
#: ...) do not. jaxleaf does not slide walls: VirtualLeaf's rule orders the accepted moves by a
#: value it never sets for the energy-lowering ones (docs/wall_sliding.md).
WALL_SLIDING = 3


def asks_for_wall_sliding(params: dict) -> bool:
    """Whether a VirtualLeaf file's parameters switch on VirtualLeaf2021's wall sliding:
    ``compatibility_level & WALL_SLIDING`` (default 0xFFFF when the file has no such
    parameter), as ``Mesh::activateWallReconfigurationing`` (src/GUI/mesh.h) tests it."""
    return bool(compatibility_level(params) & WALL_SLIDING)


def mechanics_terms(params: dict, source=None, warn: bool = True) -> tuple:
    """The energy effects a VirtualLeaf file's parameters ask for: ``("area",
    "wall_elements")`` when its ``compatibility_level`` (default 0xFFFF) has the
    ``WALL_STIFFNESS_HAMILTONIAN`` bit, else the classic ``("area", "wall_springs")``
    (``compatibility_level`` 0). A tissue without element values has the same energy either way
    (:class:`jaxleaf.mechanics.energy.WallElements`). Add ``"cell_length"`` yourself where the
    file's ``lambda_celllength`` is set.

    Wall sliding, which the same levels switch on (:func:`asks_for_wall_sliding`; every level
    with the ``WALL_STIFFNESS_HAMILTONIAN`` bit also slides), is not in jaxleaf: with ``warn``
    (default) a level that asks for it is reported in one warning naming ``source`` (e.g. the
    file), so that a run with these terms does not silently go without it."""
    level = compatibility_level(params)
    spring = "wall_elements" if level & WALL_STIFFNESS_HAMILTONIAN else "wall_springs"
    if warn and level & WALL_SLIDING:
        where = f"{source}: " if source is not None else ""
        warnings.warn(f"{where}compatibility_level {level} asks for VirtualLeaf2021's wall "
                      f"sliding (compatibility_level & {WALL_SLIDING}), which jaxleaf does not "
                      "have: the terms run without it (docs/wall_sliding.md)", stacklevel=2)
    return ("area", spring)



def name_chemicals(tissue: Tissue, chem_names, wall_chem_names, source="the file") -> None:
    """Give a tissue read by :func:`read_leafml` without names (chemicals ``c0, c1, ...``,
    transporters ``tr0, ...``) a model's names, in place; nothing else changes.

    A LeafML file names no chemicals: a VirtualLeaf plugin reads chemical ``i`` as its ``i``-th
    (the Meinhardt plugin: Y, A, H, S), so the counts must match. VirtualLeaf stores one
    transporter per chemical on both sides of every wall, whether its model has wall chemicals or
    not: a model without them takes a file whose transporters are all zero (a non-zero amount
    would be lost, so it is an error). A tissue that already has names keeps them.
    Raises :class:`LeafMLError` (one line naming ``source`` and what differs).
    """
    cn, wn = tuple(chem_names), tuple(wall_chem_names)
    dc = tuple(f"c{i}" for i in range(len(tissue.chem_names)))
    dw = tuple(f"tr{i}" for i in range(len(tissue.wall_chem_names)))
    if tissue.chem_names != dc or tissue.wall_chem_names != dw:
        return
    if len(cn) != len(dc):
        raise LeafMLError(f"{source}: the file has {len(dc)} cell chemicals per cell, the model "
                          f"needs {len(cn)} ({', '.join(cn)})")
    if wn and len(wn) != len(dw):
        raise LeafMLError(f"{source}: the file has {len(dw)} transporters per wall side, the "
                          f"model needs {len(wn)} ({', '.join(wn)})")
    if not wn and dw:
        bad = [k for k, v in tissue.wall_state.items() if np.any(np.asarray(v) != 0)]
        if bad:
            raise LeafMLError(f"{source}: wall {bad[0]} carries non-zero transporters, but the "
                              "model has no wall chemicals (they would be lost)")
        tissue.wall_state = {}
    tissue.chem_names = cn
    tissue.wall_chem_names = wn

