"""The right-hand side of the tissue's reaction-transport ODE (see :mod:`jaxleaf.chemistry.solver`
for the equations and conventions).

:func:`make_context` freezes a relaxed state's geometry (cell areas ``(C,)``, wall lengths
``(W,)``, margin flags, masks) into a :class:`Context`; :class:`VectorField` evaluates
``(dchem/dt (C, n_chem), dwall_chem/dt (W, 2, nw))`` from a model's cell dynamics, wall transport,
margin fluxes and membrane dynamics, the wall sums lifted into the cells with
``jax.ops.segment_sum``. Padding has zero derivative; ``1 / area`` and ``1 / length`` use a double
``where`` (finite gradients with padding present), and :func:`geometry_ok` makes a solve on a
degenerate live cell or wall fail instead of giving it zero flux.
"""

from __future__ import annotations

from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp

from ..mechanics.geometry import cell_areas, element_lengths, wall_lengths
from ..models._base import AbstractModel, CellView, WallView
from ..tissue.packing import TissueState
from .errors import ChemistryError


class Context(NamedTuple):
    """Everything the vector field reads besides the ODE state (geometry frozen over a solve)."""

    cell: CellView
    wall: WallView
    wall_cells: jnp.ndarray  # (W, 2) int, sentinel C
    side_mask: jnp.ndarray  # (W, 2) bool: the side's cell is live
    inv_area: jnp.ndarray  # (C,) 1/area on live cells, 0 on padding


def _safe_inv(x, ok):
    ok = ok & (x > 0)
    return jnp.where(ok, 1.0 / jnp.where(ok, x, 1.0), 0.0)


def make_context(model: AbstractModel, state: TissueState, fields: dict | None = None) -> Context:
    """Geometry and views of a (relaxed) state; ``fields`` the model's padded ``cell_fields``."""
    C = state.graph.cell_mask.shape[0]
    dt = state.data.pos.dtype
    areas = cell_areas(state)
    lengths = wall_lengths(state)
    boundary = jax.ops.segment_sum((state.graph.he_margin & state.graph.he_mask).astype(jnp.int32),
                                   state.graph.he_cell, C) > 0
    fields = dict(fields or {})
    for f in model.cell_fields:
        if f not in fields:
            raise ChemistryError(f"model {model.name!r} needs the per-cell field {f!r}: call "
                                 f"Chemistry.initial_conditions(tissue) or Chemistry.bind(tissue)")
        fields[f] = jnp.where(state.graph.cell_mask, jnp.asarray(fields[f], dt), 0.0)
    cm = state.graph.cell_mask
    cell = CellView(area=jnp.where(cm, areas, 0.0), cell_type=state.data.cell_type,
                    boundary=boundary & cm, mask=cm, target_area=state.data.target_area,
                    fields=fields)
    wc = state.graph.wall_cells
    live = (wc < C) & state.graph.wall_mask[:, None]
    # (W, 2) areas of both sides' cells (row C of the padded areas: the outside, 0)
    ext_area = jnp.concatenate([jnp.where(cm, areas, 0.0), jnp.zeros((1,), dt)])
    side_area = jnp.where(live, ext_area[jnp.minimum(wc, C)], 0.0)
    wall = WallView(length=jnp.where(state.graph.wall_mask, lengths, 0.0),
                    inv_length=_safe_inv(lengths, state.graph.wall_mask),
                    wall_type=state.graph.wall_type,
                    internal=live[:, 0] & live[:, 1], margin=live[:, 0] & ~live[:, 1],
                    mask=state.graph.wall_mask, area=side_area,
                    stiffness_length=_stiffness_length(state))
    return Context(cell=cell, wall=wall, wall_cells=wc, side_mask=live,
                   inv_area=_safe_inv(areas, cm))


def _stiffness_length(state: TissueState) -> jnp.ndarray:
    """``(W, 2)`` per wall side, the sum of stiffness x length over that side's wall elements;
    NaN where one of them has no stiffness (NaN in ``he_stiffness``), so a model can tell
    "unset" from a value; 0 for the outside and padding. The NaN is put in after the sums
    (double ``where``), so gradients through the element lengths stay finite."""
    W = state.graph.wall_mask.shape[0]
    ln = element_lengths(state)
    s = state.data.he_stiffness
    unset = state.graph.he_mask & ~jnp.isfinite(s)
    sl = jnp.where(state.graph.he_mask & ~unset, jnp.where(unset, 0.0, s) * ln, 0.0)
    seg = jnp.where(state.graph.he_mask, state.graph.he_wall * 2 + state.graph.he_side, 2 * W)
    tot = jax.ops.segment_sum(sl, seg, num_segments=2 * W + 1)[: 2 * W]
    bad = jax.ops.segment_sum(unset.astype(jnp.int32), seg, num_segments=2 * W + 1)[: 2 * W]
    return jnp.where(bad > 0, jnp.nan, tot).reshape(W, 2)


class VectorField(eqx.Module):
    """The ODE right-hand side ``(t, (chem, wall_chem), (model, ctx)) -> derivatives``."""

    convention: str = eqx.field(static=True, default="physical")

    def __call__(self, t, y, args):
        model, ctx = args
        c, w = y
        C, n = c.shape
        cm = ctx.cell.mask
        ext = jnp.concatenate([c, jnp.zeros((1, n), c.dtype)], axis=0)  # row C: outside/padding
        i1, i2 = ctx.wall_cells[:, 0], ctx.wall_cells[:, 1]
        c1, c2 = ext[i1], ext[i2]
        wall = ctx.wall
        L = wall.length[:, None]
        dc = model.cell_dynamics(c, ctx.cell)
        flux = jnp.where(wall.internal[:, None], model.transport(c1, c2, w, wall) * L, 0.0)
        bflux = jnp.where(wall.margin[:, None], model.boundary_flux(c1, w, wall) * L, 0.0)
        into1 = bflux - flux
        into2 = flux
        dw = jnp.zeros_like(w)
        if w.shape[-1] or model.wall_chemicals:
            rates = model.wall_dynamics(c1, c2, w, wall)
            dw = jnp.where(ctx.side_mask[..., None], rates.membrane, 0.0)
            if rates.cytosol is not None:
                cyt = jnp.where(ctx.side_mask[..., None], rates.cytosol, 0.0)
                into1 = into1 + cyt[:, 0]
                into2 = into2 + cyt[:, 1]
        amount = (jax.ops.segment_sum(into1, i1, num_segments=C)
                  + jax.ops.segment_sum(into2, i2, num_segments=C))
        if self.convention == "physical":
            amount = amount * ctx.inv_area[:, None]
        dc = jnp.where(cm[:, None], dc + amount, 0.0)
        return dc, dw


def geometry_ok(ctx: Context) -> jnp.ndarray:
    """``()`` bool: every live cell has a positive area and every live wall a positive length.

    The vector field guards ``1 / area`` and ``1 / length`` with a double ``where`` (so padding
    never makes NaN gradients), which would give a degenerate live cell or wall zero flux; this
    check makes such a solve fail instead (``ok`` False; :meth:`Chemistry.solve` names them)."""
    return (jnp.all(jnp.where(ctx.cell.mask, ctx.cell.area > 0, True))
            & jnp.all(jnp.where(ctx.wall.mask, ctx.wall.length > 0, True)))


__all__ = ["Context", "VectorField", "make_context", "geometry_ok"]
