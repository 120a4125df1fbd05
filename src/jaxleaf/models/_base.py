"""The model interface: what a chemistry/growth model of a plant tissue defines.

A model is an ``eqx.Module`` whose fields are its parameters (arrays, so they can be traced,
vmapped and differentiated; changing a rate never recompiles), with two class-level tuples naming
its chemicals:

- ``cell_chemicals``: chemicals inside each cell (the columns of ``Tissue.chem``); concentrations
  (amount per unit area) in the default "physical" convention.
- ``wall_chemicals``: chemicals on each membrane side of a wall (transporters such as PIN), as
  amounts (side 0 is the membrane of the wall key's first cell ``c1``, side 1 that of ``c2``).

and ``cell_fields``: per-cell host fields (``Tissue.cell[name]``, float arrays) the model reads on
the device, e.g. ``("source",)``.

The methods are written for *one tissue at once* over padded arrays; the framework masks padded
cells and walls, gathers the two cells of every wall and scatters fluxes back, so a model author
never loops over cells or looks at padding:

- :meth:`AbstractModel.cell_dynamics` ``(c, cell) -> dc/dt`` reactions inside each cell;
- :meth:`AbstractModel.transport` ``(c1, c2, w, wall) -> flux`` from cell 1 to cell 2 per unit
  wall length across internal walls (diffusion, active export);
- :meth:`AbstractModel.boundary_flux` ``(c1, w, wall) -> influx`` from the outside into the cell
  of a margin wall, per unit length. The default is zero: **the outside is no-flux** (VirtualLeaf
  instead treats it as a zero-concentration sink; a model asks for that explicitly, like
  Meinhardt's sink for A). Source/sink walls (``wall.wall_type`` aux_source/aux_sink) act only in
  models that use them here;
- :meth:`AbstractModel.wall_dynamics` ``(c1, c2, w, wall) -> WallRates`` rates of the transporters
  on both sides, and optionally the matching exchange with the cytosol (amount per time into each
  side's cell), so that e.g. PIN is conserved between membranes and cytosol;
- :meth:`AbstractModel.housekeeping` ``(state, areas, base_area) -> Housekeeping`` growth of the
  target area, division decision and type changes (vectorised, padded cells masked by the caller);
- :meth:`AbstractModel.after_housekeeping` ``(tissue) -> bool`` host hook after every step's
  housekeeping, before its divisions (VirtualLeaf's ``CellHouseKeeping`` setting wall-element
  stiffness or base lengths, every step): may change per-element values (``Tissue.elements``)
  and per-cell values on the host tissue; returns whether it changed anything the device state
  holds. A model that overrides it ends the device loop every step
  (:func:`has_host_housekeeping`); one that does not keeps the device-resident loop;
- :meth:`AbstractModel.on_divide` ``(tissue, divisions)`` host hook after divisions (default:
  concentrations copied, i.e. amounts split by area, which
  :func:`jaxleaf.mechanics.topology.divide_cell` already did);
- :meth:`AbstractModel.initial_conditions` ``(tissue)`` host: names, initial values, wall types.

Units. In the physical convention (:class:`jaxleaf.chemistry.solver.Chemistry`, default), a flux
across a wall is an amount per time, ``L_wall * transport(...)``, and the cells' concentrations
change by ``flux / area``; in VirtualLeaf's convention the flux is added to the cell value directly.
"""


import dataclasses
from typing import ClassVar, NamedTuple

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from equinox import AbstractClassVar

from ..arrays import Array, Bool, Float, Int, Scalar
from ..io.stats import cell_neighbours, margin_cells
from ..mechanics.growth import Housekeeping
from ..tissue.packing import TissueState
from ..tissue.tissue import WALL_NORMAL, WALL_SINK, WALL_SOURCE, Tissue


class CellView(NamedTuple):
    """Read-only per-cell quantities given to :meth:`AbstractModel.cell_dynamics` (all ``(C,)``).

    area: cell area (from the relaxed state, constant over a solve); cell_type: int type;
    boundary: the cell has an element on the tissue outline (margin/epidermis); mask: live cell;
    target_area: current target area; fields: the model's ``cell_fields`` by name (float).
    """

    area: Float[Array, " C"]
    cell_type: Int[Array, " C"]
    boundary: Bool[Array, " C"]
    mask: Bool[Array, " C"]
    target_area: Float[Array, " C"]
    fields: dict[str, Float[Array, " C"]]

    @property
    def source(self) -> Float[Array, " C"]:
        """``(C,)`` source flag (``cell_fields`` "source"; zeros if the model has none)."""
        s = self.fields.get("source")
        return jnp.zeros_like(self.area) if s is None else s


class WallView(NamedTuple):
    """Read-only per-wall quantities (all ``(W,)``).

    length: wall length; inv_length: ``1 / length`` (0 on padded or zero-length walls);
    wall_type: 0 normal, 1 aux_source, 2 aux_sink; internal: both sides are live cells;
    margin: side 1 is the outside; mask: live wall.
    area: ``(W, 2)`` the areas of the cells on sides 0 and 1 (0 outside and on padding).
    stiffness_length: ``(W, 2)`` per side, the sum over that cell's wall elements along the wall
    of stiffness times element length (``Data.he_stiffness``; VirtualLeaf2021's
    ``getStiffness() * getLength()``); NaN where an element of that side has no stiffness, 0
    outside and on padding. (Both default to None for views built by hand.)
    """

    length: Float[Array, " W"]
    inv_length: Float[Array, " W"]
    wall_type: Int[Array, " W"]
    internal: Bool[Array, " W"]
    margin: Bool[Array, " W"]
    mask: Bool[Array, " W"]
    area: Float[Array, "W 2"] | None = None
    stiffness_length: Float[Array, "W 2"] | None = None

    @property
    def source(self) -> Float[Array, " W"]:
        return (self.wall_type == WALL_SOURCE).astype(self.length.dtype)

    @property
    def sink(self) -> Float[Array, " W"]:
        return (self.wall_type == WALL_SINK).astype(self.length.dtype)


class WallRates(NamedTuple):
    """Rates of wall-side chemicals ``membrane`` ``(W, 2, nw)`` (amounts per time) and, optionally,
    ``cytosol`` ``(W, 2, n_chem)``: the amount per time that moves *into* the cell on each side
    (side 0: ``c1``, side 1: ``c2``). Returning ``cytosol = -membrane`` (mapped to the cytosolic
    chemical) conserves the transporter between membrane and cytosol exactly."""

    membrane: Float[Array, "W 2 nw"]
    cytosol: Float[Array, "W 2 n_chem"] | None = None


def param(default) -> eqx.field:
    """A model parameter: stored as a float array (traced under jit, so changing it never
    recompiles)."""
    return eqx.field(default=default, converter=lambda x: jnp.asarray(x, dtype=float))


class _Switch:
    """Converter of a :func:`switch` field: an integral number in ``allowed`` -> ``int``."""

    def __init__(self, allowed: tuple):
        self.allowed = allowed

    def __call__(self, x) -> int:
        v = check_switch(x, self.allowed)
        if v is None:
            raise ValueError(f"a model switch must be one of {', '.join(map(str, self.allowed))}"
                             f", got {x!r}")
        return v


def check_switch(x, allowed: tuple) -> int | None:
    """``x`` as an ``int`` if it is a number with an integral value in ``allowed`` (TOML gives
    ``1`` or ``1.0``), else ``None`` (the caller names the key: nothing is rounded)."""
    try:
        a = np.asarray(x)
    except Exception:  # noqa: BLE001  (anything that is not array-like is refused)
        return None
    if a.shape != () or not (np.issubdtype(a.dtype, np.number) or a.dtype == bool):
        return None
    f = float(a)
    if not np.isfinite(f) or f != int(f) or int(f) not in allowed:
        return None
    return int(f)


def switch(default: int, allowed: tuple = (0, 1)) -> eqx.field:
    """A model switch: a static ``int`` field (``eqx.field(static=True)``), one of ``allowed``.

    A switch picks *which* rule runs (host control flow such as "reset the membranes at a
    division"), so it is part of the model's pytree structure, not a leaf: it is never traced,
    vmapped or differentiated (a fit cannot name it), and models that differ in a switch compile
    separately (a screen runs them in different batches). Given as an integral number
    (``division_reset = 2`` or ``2.0`` in TOML); any other value is refused, not rounded."""
    allowed = tuple(int(a) for a in allowed)
    return eqx.field(default=int(default), static=True, converter=_Switch(allowed),
                     metadata={"switch": allowed})


def switch_fields(cls) -> dict:
    """``{field name: allowed values}`` of the :func:`switch` fields of a model class."""
    return {f.name: f.metadata["switch"] for f in dataclasses.fields(cls)
            if "switch" in f.metadata}


class AbstractModel(eqx.Module):
    """Base of every model (see the module docstring); abstract (``AbstractModel()`` raises).

    The abstract/final pattern (equinox's, https://docs.kidger.site/equinox/pattern): a model
    class is either abstract (subclassed, never instantiated: this class, :class:`PinModel`) or
    final (instantiated, never subclassed: every registered model). Final classes declare all
    their fields (made with :func:`param` and :func:`switch`) themselves. The hooks below
    (:data:`HOOKS`) are declared here with documented defaults ("nothing happens"), so the
    engine calls them on every model without ``hasattr`` tests; a model implements each hook it
    needs at most once along its bases (shared rules are functions, e.g. :mod:`._pin`'s), and
    any other method is never overridden (tests/models/test_model_pattern.py checks all of this).
    """

    cell_chemicals: ClassVar[tuple[str, ...]] = ()
    wall_chemicals: ClassVar[tuple[str, ...]] = ()
    cell_fields: ClassVar[tuple[str, ...]] = ()
    #: the registered name (TOML `chemistry.model`); abstract: every final model sets it
    name: AbstractClassVar[str]
    #: VirtualLeaf parameter names that differ from the field names (``transport`` is a method).
    param_aliases: ClassVar[dict] = {"transport": "transport_rate"}
    #: the hooks a model may implement (once along its bases), with defaults defined here
    HOOKS: ClassVar[tuple[str, ...]] = ("cell_dynamics", "transport", "boundary_flux",
                                        "wall_dynamics", "housekeeping", "on_divide",
                                        "initial_conditions", "after_housekeeping")
    #: the class-level declarations a model may set (once along its bases)
    DECLARATIONS: ClassVar[tuple[str, ...]] = ("cell_chemicals", "wall_chemicals", "cell_fields",
                                               "name", "param_aliases")

    # ------------------------------------------------------------------ device (vectorised)
    # The annotations are the interface every model's hooks keep (tests/test_typing.py checks
    # each registered model against them); implementations need not repeat them.
    def cell_dynamics(self, c: Float[Array, "C n_chem"], cell: CellView
                      ) -> Float[Array, "C n_chem"]:
        """``(C, n_chem)`` rates of change of the concentrations from reactions inside cells."""
        return jnp.zeros_like(c)

    def transport(self, c1: Float[Array, "W n_chem"], c2: Float[Array, "W n_chem"],
                  w: Float[Array, "W 2 nw"], wall: WallView) -> Float[Array, "W n_chem"]:
        """``(W, n_chem)`` flux from cell 1 to cell 2 per unit wall length (internal walls)."""
        return jnp.zeros_like(c1)

    def boundary_flux(self, c1: Float[Array, "W n_chem"], w: Float[Array, "W 2 nw"],
                      wall: WallView) -> Float[Array, "W n_chem"]:
        """``(W, n_chem)`` influx from the outside into the cell of each margin wall, per unit
        length. Default: none (no-flux outside)."""
        return jnp.zeros_like(c1)

    def wall_dynamics(self, c1: Float[Array, "W n_chem"], c2: Float[Array, "W n_chem"],
                      w: Float[Array, "W 2 nw"], wall: WallView) -> WallRates:
        """Rates of the wall-side chemicals ``w`` ``(W, 2, nw)``; see :class:`WallRates`."""
        return WallRates(membrane=jnp.zeros_like(w))

    def housekeeping(self, state: TissueState, areas: Float[Array, " C"],
                     base_area: Scalar) -> Housekeeping:
        """Default: no growth, no division, types unchanged."""
        return Housekeeping(target_area=state.data.target_area,
                            divide=jnp.zeros_like(state.graph.cell_mask),
                            cell_type=state.data.cell_type)

    # ------------------------------------------------------------------ host
    def after_housekeeping(self, tissue: Tissue) -> bool:
        """Host hook after each growth step's housekeeping, before its divisions (VirtualLeaf's
        ``Mesh::DoCellHouseKeeping`` runs every cell's ``CellHouseKeeping``, then the divisions
        it flagged: src/GUI/mesh.h).

        ``tissue`` holds the step's relaxed geometry, solved chemicals, target areas and cell
        types. The hook may set per-element values (``Tissue.set_element_arrays``) and per-cell
        values (``tissue.chem``, ``tissue.cell[...]``, e.g. ``tissue.cell["wall_stiffness"]``,
        VirtualLeaf2021's ``CellBase::SetWallStiffness``: the factor on the springs of the
        cell's walls, :mod:`jaxleaf.mechanics.energy`); it must not change the topology. Return
        True when it changed something the device state carries (element stiffness or base
        length, chemicals, target areas, cell types, wall stiffness), so the engine repacks
        the state.

        The default does nothing, and is never called: only a model that overrides it
        (:func:`has_host_housekeeping`) makes the engine return to the host after every step;
        every other model keeps the device-resident loop and its results bit for bit.
        """
        return False

    def on_divide(self, tissue: Tissue, divisions: list) -> None:
        """Host hook after divisions (``DivisionResult(parent, daughter, new_nodes)`` each).

        Default: nothing; the daughters already carry the parent's concentrations (so amounts are
        split by area) and wall amounts were shared by length.
        """

    def initial_conditions(self, tissue: Tissue, seed: int = 0) -> Tissue:
        """Set chemical names, initial values, wall chemicals and wall types on ``tissue``.

        Default: every chemical zero, every transporter zero, cell fields zero where missing.
        """
        set_chemicals(tissue, self.cell_chemicals, self.wall_chemicals)
        for f in self.cell_fields:
            tissue.cell.setdefault(f, np.zeros(tissue.n_cells))
        return tissue

    # ------------------------------------------------------------------ construction
    @classmethod
    def param_names(cls) -> tuple[str, ...]:
        """Field names, with VirtualLeaf's names where they differ (see ``param_aliases``)."""
        inv = {v: k for k, v in cls.param_aliases.items()}
        return tuple(inv.get(f.name, f.name) for f in dataclasses.fields(cls))

    @classmethod
    def from_params(cls, params: dict):
        """Build the model from VirtualLeaf-named parameters (missing names keep their defaults).

        Raises ValueError for a name the model does not have, listing the allowed names.
        """
        allowed = cls.param_names()
        fields = {f.name for f in dataclasses.fields(cls)}
        switches = switch_fields(cls)
        kw = {}
        for k, v in params.items():
            if k not in allowed and k not in fields:
                raise ValueError(f"unknown parameter {k!r} for model {cls.name!r}; "
                                 f"allowed: {', '.join(allowed)}")
            f = cls.param_aliases.get(k, k)
            if f in switches:
                kw[f] = check_switch(v, switches[f])
                if kw[f] is None:
                    raise ValueError(f"parameter {k!r} of model {cls.name!r} is a switch: "
                                     f"allowed {', '.join(map(str, switches[f]))}, got {v!r}")
            else:
                kw[f] = np.asarray(v, float)
        return cls(**kw)


def has_host_housekeeping(model) -> bool:
    """Whether ``model`` (a model, or None) overrides :meth:`AbstractModel.after_housekeeping`."""
    return (isinstance(model, AbstractModel)
            and type(model).after_housekeeping is not AbstractModel.after_housekeeping)


# ---------------------------------------------------------------------- host helpers
def set_chemicals(tissue: Tissue, cell_chemicals, wall_chemicals, values=None) -> None:
    """Give ``tissue`` the named chemicals; ``values`` ``(n_chem,)`` or ``(C, n_chem)`` (default 0).

    Wall-side amounts are reset to zero on every wall (shape ``(2, nw)``).
    """
    C = tissue.n_cells
    n = len(cell_chemicals)
    v = np.zeros((C, n)) if values is None else np.broadcast_to(np.asarray(values, float), (C, n))
    tissue.chem = np.array(v, float)
    tissue.chem_names = tuple(cell_chemicals) or tuple()
    tissue.wall_chem_names = tuple(wall_chemicals)
    nw = len(wall_chemicals)
    tissue.wall_state = {k: np.zeros((2, nw)) for k in tissue.topology.wall_keys} if nw else {}


def cell_centroids_host(tissue: Tissue) -> np.ndarray:
    """``(C, 2)`` vertex-mean positions (a cheap centre for picking tips and zones)."""
    return np.array([tissue.pos[r].mean(axis=0) for r in tissue.cells])


def set_tip_source_walls(tissue: Tissue, n_walls: int = 1, direction=(0.0, 1.0),
                         wall_type: int = WALL_SOURCE) -> list:
    """Mark the ``n_walls`` margin walls furthest along ``direction`` (the "tip") as ``wall_type``.

    Returns their keys. Used for static scenes made from generated tissues (VirtualLeaf's leaf
    files carry their own wall types).
    """
    topo = tissue.topology
    d = np.asarray(direction, float)
    d = d / np.linalg.norm(d)
    keys = [k for k in topo.wall_keys if k[1] == -1]
    idx = {k: i for i, k in enumerate(topo.wall_keys)}
    mid = {k: tissue.pos[topo.wall_nodes[idx[k]]].mean(axis=0) for k in keys}
    keys.sort(key=lambda k: -float(mid[k] @ d))
    chosen = keys[:n_walls]
    for k in chosen:
        tissue.wall_type[k] = wall_type
    return chosen


def wall_neighbours(tissue: Tissue, c: int) -> list:
    """Indices of the cells sharing a wall with cell ``c``, increasing
    (:func:`jaxleaf.io.stats.cell_neighbours` gives them for every cell at once)."""
    return sorted(cell_neighbours(tissue)[c])


__all__ = ["AbstractModel", "has_host_housekeeping", "CellView", "WallView", "WallRates", "param",
           "switch", "switch_fields", "check_switch", "set_chemicals",
           "margin_cells", "cell_centroids_host", "set_tip_source_walls", "wall_neighbours",
           "WALL_NORMAL", "WALL_SOURCE", "WALL_SINK"]
