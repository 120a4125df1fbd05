"""The VirtualLeaf Hamiltonian as small composable terms (Merks et al. 2011, Eq. 1).

    H = lambda_A sum_c (a_c - A_T,c)^2                      (AreaTerm)
      + lambda_M sum_c cw_c sum_{e in c} w_e (l_e - L_T)^2  (WallSprings; internal elements appear
                                                             once per cell, i.e. twice in all)
      + sum_c lambda_E,c (e_c - E_c)^2                      (CellLength; e = 4 sqrt(lambda_max / a))

or, with VirtualLeaf2021's wall-element mechanics (``WallElements``, in place of WallSprings),
per directed element e of stiffness s_e and base (rest) length b_e:

      lambda_M sum_c cw_c sum_{e in c} k (1 + s_e) b_e (l_e / b_e - 1)^2   where s_e, b_e are set
      lambda_M sum_c cw_c sum_{e in c} w_e (l_e - L_T)^2                    elsewhere

with k = ``elastic_modulus`` and cw_c the cell's wall stiffness (below); base lengths grow
plastically (:func:`plastic_base_length`).
That is jaxleaf's default per-element rule; ``WallElements(rule="virtualleaf_corner")`` (scene
key ``mechanics.element_rule``) takes VirtualLeaf2021's per-corner rule instead, whose corner
changes are the differences of no energy (:func:`_corner_rule_dH`).

Each term gives its full energy over a padded state and the exact change ``dH`` of moving one
corner of one cell (the Metropolis kernel sums corner changes per node). ``w_e`` is
``rel_perimeter_stiffness`` for elements on the outline and 1 otherwise, times the owning cell's
wall stiffness ``cell_w`` (``Data.wall_stiffness``, default 1), which multiplies both spring terms
(classic and wall-element) of that cell's elements, as VirtualLeaf2021's ``Mesh::DisplaceNodes``
(src/GUI/mesh.cpp: ``cell_w = c.GetWallStiffness(); w1 *= cell_w; w2 *= cell_w``, and
``w1 = cell_w * w_w1`` in the element formula) does. An internal element appears once per
cell, each time with its own cell's ``cell_w``. VirtualLeaf2021's other readers of the value do
not enter the energy: ``Mesh::CellSpecificStiffnessOneSide`` (src/GUI/mesh.cpp, declared in
mesh.h) is called nowhere in its sources; ``Mesh::ReconfigurationWallElement``, ``getStiffness``
and ``extractData`` (mesh.cpp) belong to wall sliding, which jaxleaf does not have;
``WallElementInfo::stiffness`` (src/Library/wallelementinfo.cpp: an element's stiffness, else
its cell's wall stiffness) feeds drawing (``Cell::Draw``) and a division's ``updateFrom``, which
:mod:`jaxleaf.mechanics.division_elements` follows. A scene builds a
:class:`Hamiltonian` holding only the terms it enables: a term not enabled is not traced, so it
is not in the compiled program.
"""

from __future__ import annotations

from typing import NamedTuple

import equinox as eqx
import jax.numpy as jnp

from ..arrays import AnyArray, Array, Float, Positions, Real
from ..tissue.packing import TissueState
from .geometry import CellSums, cell_sums, element_lengths, length_from_sums, safe_norm


class MechParams(eqx.Module):
    """Mechanical parameters (traced scalars, so changing them never recompiles).

    VirtualLeaf names: lambda_A is fixed to 1 there; ``lambda_length`` is lambda_M;
    ``edge_rest_length`` is L_T (3.09017); ``T`` temperature; ``mc_stepsize`` the proposal size.
    Each field is a 0-d array (``*batch``: a leading member axis when stacked for a batch).
    """

    lambda_area: Real[Array, "*batch"] = eqx.field(converter=jnp.asarray, default=1.0)
    lambda_length: Real[Array, "*batch"] = eqx.field(converter=jnp.asarray, default=100.0)
    edge_rest_length: Real[Array, "*batch"] = eqx.field(converter=jnp.asarray, default=3.09017)
    rel_perimeter_stiffness: Real[Array, "*batch"] = eqx.field(converter=jnp.asarray, default=2.0)
    T: Real[Array, "*batch"] = eqx.field(converter=jnp.asarray, default=1.0)
    mc_stepsize: Real[Array, "*batch"] = eqx.field(converter=jnp.asarray, default=0.4)
    energy_threshold: Real[Array, "*batch"] = eqx.field(converter=jnp.asarray, default=1000.0)
    #: VirtualLeaf2021's wall-element mechanics (``wall_elements`` term): the modulus k and the
    #: elastic limit (src/Library/parameter.cpp ``Parameter::Parameter``: 50 and
    #: ``DEFAULT_ELASTIC_LIMIT`` = 1.15, src/Library/parameter.h).
    elastic_modulus: Real[Array, "*batch"] = eqx.field(converter=jnp.asarray, default=50.0)
    elastic_limit: Real[Array, "*batch"] = eqx.field(converter=jnp.asarray, default=1.15)


class Corner(NamedTuple):
    """One proposed corner move: node x -> x_new in cell ``cell`` between ``xp`` and ``xn``.

    Shapes are broadcast batch shapes (e.g. ``(S, D)`` for S nodes of D corners each); points
    ``(..., 2)`` are relative to the cell's reference point. ``sums`` are the cell's current sums,
    ``dsums`` their change under the move, ``w_prev``/``w_next`` the stiffness weights of the
    elements ``xp -> x`` and ``x -> xn``; ``s_prev``/``s_next`` and ``bl_prev``/``bl_next`` the
    per-element stiffness and base length of those two elements (``Data.he_stiffness``,
    ``he_base_length``), gathered only when a term ``needs_elements`` (else None).
    """

    x: jnp.ndarray
    x_new: jnp.ndarray
    xp: jnp.ndarray
    xn: jnp.ndarray
    cell: jnp.ndarray
    sums: CellSums
    dsums: CellSums
    w_prev: jnp.ndarray
    w_next: jnp.ndarray
    s_prev: jnp.ndarray | None = None
    s_next: jnp.ndarray | None = None
    bl_prev: jnp.ndarray | None = None
    bl_next: jnp.ndarray | None = None


class AreaTerm(eqx.Module):
    """``lambda_A (a - A_T)^2`` per cell."""

    needs_moments = False
    needs_elements = False

    def full(self, state: TissueState, params: MechParams, sums: CellSums,
             pos: Float[AnyArray, "N 2"]) -> Float[Array, ""]:
        d = sums.a - state.data.target_area
        return params.lambda_area * jnp.sum(jnp.where(state.graph.cell_mask, d * d, 0.0))

    def corner(self, state, params, k: Corner) -> jnp.ndarray:
        at = state.data.target_area[k.cell]
        d0 = k.sums.a - at
        d1 = d0 + k.dsums.a
        return params.lambda_area * (d1 * d1 - d0 * d0)


class WallSprings(eqx.Module):
    """``lambda_M w_e (l_e - L_T)^2`` per directed element."""

    needs_moments = False
    needs_elements = False

    def full(self, state: TissueState, params: MechParams, sums: CellSums,
             pos: Float[AnyArray, "N 2"]) -> Float[Array, ""]:
        ln = element_lengths(state, pos)
        w = jnp.where(state.graph.he_margin, params.rel_perimeter_stiffness, 1.0)
        w = w * _element_cell_w(state)
        d = ln - params.edge_rest_length
        return params.lambda_length * jnp.sum(jnp.where(state.graph.he_mask, w * d * d, 0.0))

    def corner(self, state, params, k: Corner) -> jnp.ndarray:
        L = params.edge_rest_length

        def e(a, b):
            d = safe_norm(b - a) - L
            return d * d

        dp = e(k.xp, k.x_new) - e(k.xp, k.x)
        dn = e(k.x_new, k.xn) - e(k.x, k.xn)
        cw = state.data.wall_stiffness[k.cell]
        return params.lambda_length * (k.w_prev * cw * dp + k.w_next * cw * dn)


class CellLength(eqx.Module):
    """``lambda_E (e - E)^2`` per cell, with per-cell ``lambda_length`` and ``target_length``."""

    needs_moments = True
    needs_elements = False

    def full(self, state: TissueState, params: MechParams, sums: CellSums,
             pos: Float[AnyArray, "N 2"]) -> Float[Array, ""]:
        e = length_from_sums(sums)
        d = e - state.data.target_length
        return jnp.sum(jnp.where(state.graph.cell_mask, state.data.lambda_length * d * d, 0.0))

    def corner(self, state, params, k: Corner) -> jnp.ndarray:
        new = CellSums(*[s + ds for s, ds in zip(k.sums, k.dsums)])
        E = state.data.target_length[k.cell]
        d0 = length_from_sums(k.sums) - E
        d1 = length_from_sums(new) - E
        return state.data.lambda_length[k.cell] * (d1 * d1 - d0 * d0)


def _element_cell_w(state: TissueState) -> Float[Array, " E"]:
    """``(E,)`` the wall stiffness ``cell_w`` of each directed element's own cell
    (``Data.wall_stiffness[he_cell]``; padding elements read a clamped cell, and are masked)."""
    return state.data.wall_stiffness[state.graph.he_cell]


def _element_active(stiffness, base):
    """Where an element's own formula applies: VirtualLeaf2021's ``extractWallData``
    (src/GUI/mesh.cpp) adds the base length only for a non-NaN stiffness (a NaN base length
    makes the sum NaN), and ``Mesh::DisplaceNodes`` tests the sum ``> 0``."""
    return jnp.isfinite(stiffness) & jnp.isfinite(base) & (base > 0)


def _element_energy(params, ln, stiffness, base, w):
    """Energy (without lambda_M) of directed elements of lengths ``ln``, per-element
    ``stiffness`` and ``base`` length and margin weight ``w`` (broadcast shapes).

    VirtualLeaf2021, src/GUI/mesh.cpp ``Mesh::DisplaceNodes`` with
    ``activateWallStiffnessHamiltonian``:
    ``calculateWallStiffness``/``extractWallData`` add an element's stiffness to a weight that
    starts at 1 and its base length to a sum that starts at 0, both only when the stiffness is
    not NaN; where the base length is then positive the element's energy is
    ``elastic_modulus * cell_w * (1 + s) * bl * (l / bl - 1)^2`` (no margin factor), else the
    classic ``cell_w * w (l - L_T)^2``; ``cell_w`` (the cell's ``Data.wall_stiffness``) is
    applied by the callers, on both branches. VirtualLeaf decides per moved corner (both elements
    at the node need a base length); jaxleaf decides per element by default, so that the corner
    changes are exact differences of one energy (``WallElements(rule="virtualleaf_corner")``
    decides per corner, :func:`_corner_rule_dH`).
    """
    active = _element_active(stiffness, base)
    b = jnp.where(active, base, 1.0)
    k = jnp.where(active, stiffness, 0.0)
    r = ln / b - 1.0
    d = ln - params.edge_rest_length
    return jnp.where(active, params.elastic_modulus * (1.0 + k) * b * r * r, w * d * d)


def _corner_rule_dH(params, k: Corner) -> jnp.ndarray:
    """``lambda_M`` times VirtualLeaf2021's wall-spring change of one corner move, decided per
    moved corner (broadcast shape of ``k.x[..., 0]``).

    src/GUI/mesh.cpp ``Mesh::DisplaceNodes`` (with ``activateWallStiffnessHamiltonian``):
    ``calculateWallStiffness`` loops over the cell's wall elements; the element that ends at
    the node (``isTo``, ``xp -> x``) feeds ``w_w1``/``bl_minus_1``, the one that starts there
    (``isFrom``, ``x -> xn``) ``w_w2``/``bl_plus_1``, each through ``extractWallData``
    (weight from 1 plus the stiffness, base length from 0 plus the base length, both only for
    a non-NaN stiffness). Then, only if ``bl_minus_1 > 0 && bl_plus_1 > 0``::

        length_dh += k w1 bl1 ((l1'/bl1 - 1)^2 - (l1/bl1 - 1)^2)
                   + k w2 bl2 ((l2'/bl2 - 1)^2 - (l2/bl2 - 1)^2),  w1,2 = cell_w (1 + s1,2)

    else, for BOTH elements (even one with its own values), the classic
    ``2 L_T (w1 (l1 - l1') + w2 (l2 - l2')) + w1 (l1'^2 - l1^2) + w2 (l2'^2 - l2^2)``
    = ``w1 ((l1' - L_T)^2 - (l1 - L_T)^2) + w2 (...)`` with the margin weights ``w1, w2``
    times ``cell_w`` (the cell's ``Data.wall_stiffness``: a factor on both branches, applied
    by :meth:`WallElements.corner`). ``length_dh`` is scaled by ``lambda_length`` there, as
    here. Unlike the per-element rule, this is not the difference of any energy of the
    positions: whether an element counts as stiff depends on its neighbour at the moved node.
    """
    L = params.edge_rest_length
    lp0, lp1 = safe_norm(k.x - k.xp), safe_norm(k.x_new - k.xp)
    ln0, ln1 = safe_norm(k.xn - k.x), safe_norm(k.xn - k.x_new)
    both = _element_active(k.s_prev, k.bl_prev) & _element_active(k.s_next, k.bl_next)
    # placeholders where not ``both``, so the unused branch stays finite (no NaN in gradients)
    bp = jnp.where(both, k.bl_prev, 1.0)
    bn = jnp.where(both, k.bl_next, 1.0)
    sp = jnp.where(both, k.s_prev, 0.0)
    sn = jnp.where(both, k.s_next, 0.0)

    def sq(v):
        return v * v

    elem = params.elastic_modulus * (
        (1.0 + sp) * bp * (sq(lp1 / bp - 1.0) - sq(lp0 / bp - 1.0))
        + (1.0 + sn) * bn * (sq(ln1 / bn - 1.0) - sq(ln0 / bn - 1.0)))
    classic = (k.w_prev * (sq(lp1 - L) - sq(lp0 - L))
               + k.w_next * (sq(ln1 - L) - sq(ln0 - L)))
    return params.lambda_length * jnp.where(both, elem, classic)


#: the ``rule`` of :class:`WallElements` (scene key ``mechanics.element_rule``)
ELEMENT_RULES = ("per_element", "virtualleaf_corner")


class WallElements(eqx.Module):
    """VirtualLeaf2021's wall-element springs (its ``compatibility_level`` bit 1,
    ``WALL_STIFFNESS_HAMILTONIAN``, src/GUI/mesh.h): ``lambda_M k (1 + s_e) b_e (l_e / b_e - 1)^2``
    per directed element with a stiffness ``s_e`` and a positive base length ``b_e``, the
    classic ``lambda_M w_e (l_e - L_T)^2`` of :class:`WallSprings` on every other element (see
    :func:`_element_energy`). It replaces ``wall_springs``: a tissue with no element values
    set has exactly WallSprings' energy. Its base lengths grow plastically between sweeps
    (:func:`plastic_base_length`, applied by :func:`jaxleaf.mechanics.metropolis.relax`).

    ``rule`` (static) says where the element formula applies in a corner move:

    * ``"per_element"`` (default): on each element with its own values; ``corner`` is then
      exactly the change of ``full`` (the Metropolis kernel's dH is an energy difference).
    * ``"virtualleaf_corner"``: VirtualLeaf2021's per-corner rule (:func:`_corner_rule_dH`):
      on both elements at the moved node when both have their values, else the classic springs
      on both. That dH is the change of no energy of the positions, so ``full`` cannot match
      it: ``full`` stays the per-element energy (what a run reports as its energy, and what
      :mod:`jaxleaf.mechanics.equilibrium`, which minimises ``full``, refuses to use: see
      :attr:`Hamiltonian.exact_dH`). Relaxation only sums corner changes (its criteria use
      the accepted dH, as VirtualLeaf's), so it runs VirtualLeaf's dynamics.
    """

    rule: str = eqx.field(static=True, default="per_element")
    needs_moments = False
    needs_elements = True

    def __check_init__(self):
        if self.rule not in ELEMENT_RULES:
            raise ValueError(f"unknown wall-element rule {self.rule!r}; allowed: "
                             + ", ".join(ELEMENT_RULES))

    @property
    def exact_dH(self) -> bool:
        """``corner`` is exactly the change of ``full`` (only with the per-element rule)."""
        return self.rule == "per_element"

    def full(self, state: TissueState, params: MechParams, sums: CellSums,
             pos: Float[AnyArray, "N 2"]) -> Float[Array, ""]:
        ln = element_lengths(state, pos)
        w = jnp.where(state.graph.he_margin, params.rel_perimeter_stiffness, 1.0)
        e = _element_energy(params, ln, state.data.he_stiffness, state.data.he_base_length, w)
        e = _element_cell_w(state) * e
        return params.lambda_length * jnp.sum(jnp.where(state.graph.he_mask, e, 0.0))

    def corner(self, state, params, k: Corner) -> jnp.ndarray:
        cw = state.data.wall_stiffness[k.cell]
        if self.rule == "virtualleaf_corner":
            return cw * _corner_rule_dH(params, k)

        def e(a, b, s, bl, w):
            return _element_energy(params, safe_norm(b - a), s, bl, w)

        dp = (e(k.xp, k.x_new, k.s_prev, k.bl_prev, k.w_prev)
              - e(k.xp, k.x, k.s_prev, k.bl_prev, k.w_prev))
        dn = (e(k.x_new, k.xn, k.s_next, k.bl_next, k.w_next)
              - e(k.x, k.xn, k.s_next, k.bl_next, k.w_next))
        return params.lambda_length * (cw * dp + cw * dn)


def plastic_base_length(state: TissueState, params: MechParams,
                        pos: Positions | None = None) -> Float[Array, " E"]:
    """``(E,)`` base lengths after VirtualLeaf2021's plastic update (src/GUI/mesh.cpp
    ``Mesh::WallRelaxation``, with src/Library/wallelementinfo.cpp ``plasticStretch`` and
    ``updateBaseLength``): an element stretched past the elastic limit, ``l > elastic_limit *
    b``, gets ``b = l / elastic_limit``; an element whose base length is unset (NaN) gets the
    same. VirtualLeaf does this for every element that has a ``WallElement`` (after reading a
    LeafML file, every element: src/GUI/qtxmlwrite.cpp ``Cell::XMLRead``), at the start of every
    time step, i.e. before every Monte Carlo sweep (src/GUI/VirtualLeaf.cpp ``TIMESTEP``); so does
    :func:`jaxleaf.mechanics.metropolis.relax` when the ``wall_elements`` term is enabled."""
    ln = element_lengths(state, pos)
    lim = params.elastic_limit
    bl = state.data.he_base_length
    grow = jnp.isnan(bl) | (ln > lim * jnp.where(jnp.isnan(bl), 0.0, bl))
    return jnp.where(state.graph.he_mask & grow, ln / lim, bl)


TERMS = {"area": AreaTerm, "wall_springs": WallSprings, "cell_length": CellLength,
         "wall_elements": WallElements}


class Hamiltonian(eqx.Module):
    """The enabled energy terms (static structure: which terms exist is fixed at trace time)."""

    terms: tuple = eqx.field(static=True)

    @classmethod
    def from_names(cls, names, element_rule: str = "per_element") -> Hamiltonian:
        """The terms ``names`` (keys of ``TERMS``); ``element_rule`` is the ``rule`` of the
        ``wall_elements`` term (:data:`ELEMENT_RULES`; ignored without that term)."""
        if element_rule not in ELEMENT_RULES:
            raise ValueError(f"unknown wall-element rule {element_rule!r}; allowed: "
                             + ", ".join(ELEMENT_RULES))
        unknown = [n for n in names if n not in TERMS]
        if unknown:
            raise ValueError(f"unknown energy term {unknown[0]!r}; allowed: {sorted(TERMS)}")
        if "wall_springs" in names and "wall_elements" in names:
            raise ValueError("energy terms 'wall_springs' and 'wall_elements' together count the "
                             "wall springs twice; 'wall_elements' includes the classic springs "
                             "of elements without stiffness: enable one of them")
        return cls(terms=tuple(WallElements(rule=element_rule) if n == "wall_elements"
                               else TERMS[n]() for n in TERMS if n in names))

    @property
    def exact_dH(self) -> bool:
        """Every term's corner change is exactly the change of its energy (False with
        ``WallElements(rule="virtualleaf_corner")``): what needs the Metropolis dH to be an
        energy difference, or minimises ``energy`` in its place, checks this."""
        return all(getattr(t, "exact_dH", True) for t in self.terms)

    @property
    def needs_moments(self) -> bool:
        return any(t.needs_moments for t in self.terms)

    @property
    def needs_elements(self) -> bool:
        """A term reads the per-element stiffness and base length (and base lengths grow
        plastically during a relaxation)."""
        return any(t.needs_elements for t in self.terms)

    def energy(self, state: TissueState, params: MechParams,
               pos: Positions | None = None) -> Float[Array, ""]:
        """Total energy of the state (a 0-d array, energy units), at ``pos`` if given."""
        pos = state.data.pos if pos is None else pos
        sums = cell_sums(state, pos, moments=self.needs_moments)
        return sum((t.full(state, params, sums, pos) for t in self.terms), jnp.zeros((), pos.dtype))

    def corner_dH(self, state, params, k: Corner) -> jnp.ndarray:
        return sum((t.corner(state, params, k) for t in self.terms), jnp.zeros_like(k.x[..., 0]))
