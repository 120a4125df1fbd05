"""The device state: a Tissue packed into fixed-capacity, padded arrays (an ``eqx.Module``).

Every array's leading size is a capacity (a power of two, never shrinking during a run), so a
growing tissue recompiles only when it crosses a capacity; within capacity, every topology update
produces arrays of the same shapes and dtypes and the jitted kernels are reused. Index arrays are
padded with a sentinel equal to the capacity of what they index; masks are derived from that.
Gathers clamp out-of-range indices (results are then masked) and scatters/segment sums drop them.

The same pytree is jitted, vmapped over a batch (stack members of equal capacity), carried through
diffrax (as constants of the vector field) and differentiated (positions, chemicals, parameters).

Graph and data (issue #18, after MJX's Model/Data split): a packed tissue is the pair
:class:`TissueState` ``(graph, data)``.

- :class:`Graph`: the topology (node, half-edge, cell and wall tables and masks, the outline) and
  the colour tables of the checkerboard sweep; built by :func:`pack` from the host topology and
  never changed on the device: it changes only when the host topology changes (divisions,
  yielding) and the tissue is repacked.
- :class:`Data`: what the device stages read and return: positions, cell chemicals, wall-side
  chemicals (transporters), target areas and the other per-cell mechanical values, cell types,
  the per-element stiffnesses and base lengths (plastic), the chemistry's dilution reference
  areas, time and step. :func:`unpack_into` copies it back into the host tissue.

Kernels take the pair and read each array from its half (``state.graph.he_node``,
``state.data.pos``); a stage that changes only data returns new data
(:func:`jaxleaf.chemistry.solver.chemistry_stage` is a pure function of (model, graph, data)).
Field annotations are jaxtyping shapes (:mod:`jaxleaf.arrays`) in the capacities' names, with
``n_chem`` / ``nw`` the cell / wall-side chemicals (documentation, not checked at run time; a
batch adds a leading member axis, a fetched ``Data`` holds numpy arrays; ``B`` here is the
margin-element capacity, not a batch). The pair
is kept, instead of two arguments everywhere, because one pytree is what jit, vmap, a
batch's stacking, diffrax and the exported programs carry; it has no forwarding attributes, so no
read hides which half it uses.
"""

from __future__ import annotations

from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ..arrays import Array, Bool, Float, Int
from ..precision import require_x64
from .colouring import assign_colours
from .tissue import Tissue


def _pow2(n: int, lo: int = 8) -> int:
    n = max(int(n), lo)
    return 1 << (n - 1).bit_length()


#: Capacity sizes per octave: 1 rounds up to powers of two, 2 to {1, 1.5} x powers of two,
#: 4 to {1, 1.25, 1.5, 1.75} x ... (finer: less padded work per sweep, more capacity levels to
#: compile while a tissue grows; benchmarks/README.md, "Capacities").
CAPACITY_STEPS = 1


def _round_up(n: int, lo: int = 8, steps: int | None = None) -> int:
    """``n`` rounded up to the next capacity size (at least ``lo``; see :data:`CAPACITY_STEPS`)."""
    steps = CAPACITY_STEPS if steps is None else steps
    p = _pow2(n, lo)
    if steps <= 1 or p <= 8 * steps:
        return p
    q = p // (2 * steps)  # the grid spacing in the octave (p/2, p]
    return max(lo, -(-max(int(n), lo) // q) * q)


class Capacity(NamedTuple):
    """Capacities (static shapes). ``G``: colours, ``S``: nodes per colour, ``Sc``: corners per
    colour, ``P``: (corner, element of the same cell) pairs per colour, tested for crossings,
    ``B``: margin elements, ``Sm``: margin nodes per colour."""

    N: int
    E: int
    C: int
    W: int
    G: int
    S: int
    Sc: int
    P: int
    B: int
    Sm: int

    def grow(self, other: Capacity) -> Capacity:
        return Capacity(*[max(a, b) for a, b in zip(self, other)])


class Graph(eqx.Module):
    """The topology of a packed tissue: index tables, masks and colour tables. Shapes use the
    capacities of :class:`Capacity`; index arrays are padded with the sentinel named.

    Changes only when the host topology changes (divisions, yielding) and the tissue is repacked:
    no device kernel writes it. (``wall_type`` is here because wall types are set on the host and
    remapped with the walls.)
    """

    node_mask: Bool[Array, " N"]
    node_fixed: Bool[Array, " N"]
    node_boundary: Bool[Array, " N"]
    he_node: Int[Array, " E"]  # sentinel N
    he_next: Int[Array, " E"]
    he_prev: Int[Array, " E"]
    he_cell: Int[Array, " E"]  # sentinel C
    he_previ: Int[Array, " E"]  # index of the previous corner's half-edge, sentinel E
    he_margin: Bool[Array, " E"]  # the element lies on the outline
    he_wall: Int[Array, " E"]  # wall id, sentinel W
    he_side: Int[Array, " E"]  # 0/1 side of the wall the cell is on
    he_mask: Bool[Array, " E"]
    cell_mask: Bool[Array, " C"]
    cell_ref: Int[Array, " C"]  # reference node (first ring node), for round-off
    wall_cells: Int[Array, "W 2"]  # outside and padding = C
    wall_mask: Bool[Array, " W"]
    wall_type: Int[Array, " W"]
    colour_nodes: Int[Array, "G S"]  # movable nodes of each colour, sentinel N
    # Per-colour corner tables (a corner = one cell's view of a moving node), precomputed on the
    # host so the kernel does no index-of-index gathers:
    col_corners: Int[Array, "G Sc"]  # half-edge of the corner, sentinel E
    col_corner_rank: Int[Array, "G Sc"]  # corner node's slot in colour_nodes, sentinel S
    col_corner_cell: Int[Array, "G Sc"]  # cell, sentinel C
    col_corner_prev: Int[Array, "G Sc"]  # previous node in the ring
    col_corner_next: Int[Array, "G Sc"]  # next node in the ring
    col_corner_mprev: Bool[Array, "G Sc"]  # element prev -> node is on the margin
    col_corner_mnext: Bool[Array, "G Sc"]  # element node -> next is on the margin
    # (moving corner, element of the same cell) pairs for the crossing test; elements incident to
    # the moving node are left out on the host.
    col_pair_rank: Int[Array, "G P"]  # slot of the moving node, sentinel S
    col_pair_a1: Int[Array, "G P"]  # corner's previous node
    col_pair_a2: Int[Array, "G P"]  # corner's next node
    col_pair_u: Int[Array, "G P"]  # element start node
    col_pair_v: Int[Array, "G P"]  # element end node
    col_pair_free1: Bool[Array, "G P"]  # element not incident to a1 (test a1 -> x')
    col_pair_free2: Bool[Array, "G P"]  # element not incident to a2 (test x' -> a2)
    # margin nodes of each colour as ranks into colour_nodes, sentinel S
    colour_margin: Int[Array, "G Sm"]
    n_colours: Int[Array, ""]  # colours in use
    margin_hes: Int[Array, " B"]  # margin half-edges, sentinel E
    out_prev: Int[Array, " N"]  # previous outline node (margin nodes), else N
    out_next: Int[Array, " N"]  # next outline node

    @property
    def capacity(self) -> Capacity:
        G, S = self.colour_nodes.shape
        return Capacity(
            N=self.node_mask.shape[0], E=self.he_node.shape[0], C=self.cell_mask.shape[0],
            W=self.wall_mask.shape[0], G=G, S=S, Sc=self.col_corners.shape[1],
            P=self.col_pair_rank.shape[1], B=self.margin_hes.shape[0],
            Sm=self.colour_margin.shape[1],
        )


class Data(eqx.Module):
    """The dynamic arrays of a packed tissue: what the device stages (relaxation, chemistry,
    housekeeping) read and return, on the topology of a :class:`Graph`.

    Positions are in VirtualLeaf length units; chemicals per cell are concentrations (amount per
    area) unless a model says otherwise; wall chemicals are amounts per membrane side.
    """

    pos: Float[Array, "N 2"]
    # VirtualLeaf2021's per-element WallElement values (Tissue.elements; NaN = unset, and in
    # padding), read only by the ``wall_elements`` energy term; the base length grows
    # plastically during relaxation:
    he_stiffness: Float[Array, " E"]
    he_base_length: Float[Array, " E"]
    target_area: Float[Array, " C"]
    target_length: Float[Array, " C"]
    lambda_length: Float[Array, " C"]
    # VirtualLeaf2021's per-cell wall stiffness ``cell_w`` (Tissue.cell["wall_stiffness"],
    # default 1; 1 in padding), the factor on the springs of the cell's own elements in both
    # spring terms (jaxleaf.mechanics.energy); set on the host (a model's after_housekeeping)
    wall_stiffness: Float[Array, " C"]
    cell_type: Int[Array, " C"]
    chem: Float[Array, "C n_chem"]
    wall_chem: Float[Array, "W 2 nw"]
    # the dilution reference: each cell's area when its concentrations were last set
    # (Tissue.ref_area; NaN = unset, 0 in padding), see jaxleaf.chemistry.solver
    ref_area: Float[Array, " C"]
    time: Float[Array, ""]
    step: Int[Array, ""]


class TissueState(eqx.Module):
    """A packed tissue: the pair (:class:`Graph`, :class:`Data`), as MJX pairs Model and Data.

    The pair is kept (rather than passing ``graph`` and ``data`` everywhere) because one pytree is
    what a run carries through ``jit``, ``vmap`` (a batch stacks members' pairs), diffrax and the
    exported programs; every read names its half (``state.graph.he_node``, ``state.data.pos``),
    and stages that only change data return new data
    (:func:`jaxleaf.chemistry.solver.chemistry_stage`).
    """

    graph: Graph
    data: Data

    @property
    def capacity(self) -> Capacity:
        return self.graph.capacity


#: Smallest capacities: small tissues all share one compiled program.
MIN_CAPACITY = Capacity(N=64, E=128, C=16, W=64, G=16, S=16, Sc=32, P=256, B=32, Sm=8)
#: Capacities that get headroom when they overflow (sizes that grow with the tissue); the colour
#: count is structural and only rounded up (no headroom).
_GROWS = Capacity(N=True, E=True, C=True, W=True, G=False, S=True, Sc=True, P=True, B=True,
                  Sm=True)


def needed_capacity(t: Tissue) -> Capacity:
    topo = t.topology
    col = assign_colours(t)
    movable = ~t.node_fixed
    G = int(col.max()) + 1 if len(col) else 1
    cnt = np.bincount(col[movable], minlength=G) if movable.any() else np.zeros(G, int)
    bcnt = np.bincount(col[movable & topo.node_boundary], minlength=G)
    lens = np.diff(topo.offsets)
    hcol = col[topo.he_node]
    hmov = movable[topo.he_node]
    ccnt = np.bincount(hcol[hmov], minlength=G)
    pcnt = np.bincount(hcol[hmov], weights=lens[topo.he_cell][hmov], minlength=G)
    return Capacity(
        N=t.n_nodes, E=len(topo.he_node), C=t.n_cells, W=len(topo.wall_keys), G=G,
        S=int(cnt.max(initial=1)), Sc=int(ccnt.max(initial=1)), P=int(pcnt.max(initial=1)),
        B=int((topo.he_twin < 0).sum()), Sm=int(bcnt.max(initial=1)),
    )


#: Default headroom of a growing tissue. Measured (Fig. 2A from one cell to 1024 cells, 2-core
#: CPU): 1.5 instead of 2 ran the sweeps 1.27x faster (47.7 s vs 60.4 s; padded slots cost work)
#: for 6.5 s more compilation (more capacity levels); 1.25 compiled 1.5x longer again at 256 cells.
DEFAULT_HEADROOM = 1.5


def pack(t: Tissue, cap: Capacity | None = None, dtype=jnp.float64,
         headroom: float = DEFAULT_HEADROOM, device: bool = True) -> TissueState:
    """Pack a host Tissue into a :class:`TissueState` of at least capacity ``cap``.

    ``headroom``: on a first pack or an overflow, the sizes that grow with the tissue get this
    factor before rounding up to a power of two (1.5: a growing tissue; 1: a tissue whose topology
    never changes, e.g. a chemistry-only scene, where padding is pure cost: on VirtualLeaf's
    293-cell leaf 1024 cell slots instead of 512, ~1.3x slower solves, benchmarks/README.md).
    ``device=False``: the same arrays as numpy, not transferred (a row that
    :class:`jaxleaf.BatchSimulation` copies into its stacked batch on the host anyway).
    """
    if headroom < 1.0:
        raise ValueError(f"headroom must be >= 1, got {headroom}")
    # float64 state with x64 off would become float32 arrays without a word
    require_x64(f"a {np.dtype(dtype)} TissueState (pack)", dtype)
    need = needed_capacity(t)
    if cap is None or any(n > c for n, c in zip(need, cap)):
        # Overflow (or first pack): grow every capacity together with headroom, so a growing
        # tissue recompiles a few times per doubling instead of once per array that overflows.
        head = Capacity(*[_round_up(int(np.ceil((headroom if grows else 1.0) * n)), lo)
                          for n, grows, lo in zip(need, _GROWS, MIN_CAPACITY)])
        cap = head if cap is None else cap.grow(head)
    topo = t.topology
    N, E, C, W = cap.N, cap.E, cap.C, cap.W
    n, m, c, w = t.n_nodes, len(topo.he_node), t.n_cells, len(topo.wall_keys)
    fdt = np.dtype(dtype)

    def padi(a, size, fill):
        out = np.full(size, fill, np.int32)
        out[: len(a)] = a
        return out

    def padf(a, size, fill=0.0):
        out = np.full((size,) + np.shape(a)[1:], fill, fdt)
        out[: len(a)] = a
        return out

    def padb(a, size):
        out = np.zeros(size, bool)
        out[: len(a)] = a
        return out

    pos = padf(t.pos, N)
    node_mask = padb(np.ones(n, bool), N)
    # colour tables (movable nodes only)
    col = t.colour
    movable = np.nonzero(~t.node_fixed)[0]
    G = int(col.max()) + 1 if n else 1

    def colour_table(nodes, width):
        tab = np.full((cap.G, width), N, np.int32)
        cn = col[nodes]
        o = np.argsort(cn, kind="stable")
        nodes, cn = nodes[o], cn[o]
        f = np.searchsorted(cn, np.arange(G))
        r = np.arange(len(nodes)) - f[cn]
        tab[cn, r] = nodes
        return tab

    colour_nodes = colour_table(movable, cap.S)
    # Margin nodes per colour, stored as their rank in the colour's node list (sentinel S), so the
    # kernel can reuse the proposals it drew for them.
    rank_of = np.full(n, cap.S, np.int32)
    gg, rr = np.nonzero(colour_nodes < N)
    rank_of[colour_nodes[gg, rr]] = rr
    mnodes = movable[topo.node_boundary[movable]]
    colour_margin = colour_table(mnodes, cap.Sm)
    colour_margin = np.where(colour_margin < N, rank_of[np.minimum(colour_margin, n - 1)], cap.S)
    colour_margin = colour_margin.astype(np.int32)
    # Corners of each colour, and (corner, element of the same cell) pairs for the crossing test.
    lens = np.diff(topo.offsets)
    hmov = ~t.node_fixed[topo.he_node]
    hs = np.nonzero(hmov)[0]
    hcol = col[topo.he_node[hs]]
    o = np.argsort(hcol, kind="stable")
    hs, hcol = hs[o], hcol[o]
    slot = np.arange(len(hs)) - np.searchsorted(hcol, np.arange(G))[hcol]
    col_corners = np.full((cap.G, cap.Sc), E, np.int32)
    col_corners[hcol, slot] = hs
    col_corner_rank = np.full((cap.G, cap.Sc), cap.S, np.int32)
    col_corner_rank[hcol, slot] = rank_of[topo.he_node[hs]]
    def ctab(vals, fill, dtype=np.int32):
        out = np.full((cap.G, cap.Sc), fill, dtype)
        out[hcol, slot] = vals
        return out

    hmargin = topo.he_twin < 0
    col_corner_cell = ctab(topo.he_cell[hs], C)
    col_corner_prev = ctab(topo.he_prev[hs], N)
    col_corner_next = ctab(topo.he_next[hs], N)
    col_corner_mprev = ctab(hmargin[topo.he_previ[hs]], False, bool)
    col_corner_mnext = ctab(hmargin[hs], False, bool)
    plen = lens[topo.he_cell[hs]]
    pc = np.repeat(np.arange(len(hs)), plen)  # index into hs
    within = np.arange(len(pc)) - np.repeat(np.cumsum(plen) - plen, plen)
    pe = topo.offsets[topo.he_cell[hs[pc]]] + within
    pv_, pu_ = topo.he_node[hs[pc]], topo.he_node[pe]
    pw_ = topo.he_next[pe]
    # elements incident to the moving node never cross its new ones
    keep = (pu_ != pv_) & (pw_ != pv_)
    pc, pe, pu_, pw_ = pc[keep], pe[keep], pu_[keep], pw_[keep]
    a1, a2 = topo.he_prev[hs[pc]], topo.he_next[hs[pc]]
    pg = hcol[pc]
    pslot = np.arange(len(pc)) - np.searchsorted(pg, np.arange(G))[pg]

    def ptab(vals, fill, dtype=np.int32):
        out = np.full((cap.G, cap.P), fill, dtype)
        out[pg, pslot] = vals
        return out

    col_pair_rank = ptab(rank_of[topo.he_node[hs[pc]]], cap.S)
    col_pair_a1, col_pair_a2 = ptab(a1, N), ptab(a2, N)
    col_pair_u, col_pair_v = ptab(pu_, N), ptab(pw_, N)
    col_pair_free1 = ptab((pu_ != a1) & (pw_ != a1), False, bool)
    col_pair_free2 = ptab((pu_ != a2) & (pw_ != a2), False, bool)
    margin = topo.he_twin < 0
    margin_hes = padi(np.nonzero(margin)[0], cap.B, E)
    out_prev = np.full(N, N, np.int32)
    out_next = np.full(N, N, np.int32)
    ol = topo.outline
    if len(ol):
        out_next[ol] = np.roll(ol, -1)
        out_prev[ol] = np.roll(ol, 1)
    wall_cells = np.where(topo.wall_cells < 0, C, topo.wall_cells)
    wc = np.full((W, 2), C, np.int32)
    wc[:w] = wall_cells
    wchem = np.zeros((W, 2, t.n_wall_chem), fdt)
    wchem[:w] = t.wall_chem_array()
    he_stiff, he_base = t.element_arrays()
    if t.ref_area is None:  # no dilution reference yet (see Chemistry.bind): NaN, "unset"
        ref_area = padf(np.full(c, np.nan), C)
    elif len(t.ref_area) != c:
        raise ValueError(f"pack: the tissue has {c} cells but {len(t.ref_area)} dilution "
                         "reference areas (Tissue.ref_area; cells divided without "
                         "split_reference_areas)")
    else:
        ref_area = padf(t.ref_area, C)
    graph = dict(
        node_mask=node_mask,
        node_fixed=padb(t.node_fixed, N),
        node_boundary=padb(topo.node_boundary, N),
        he_node=padi(topo.he_node, E, N),
        he_next=padi(topo.he_next, E, N),
        he_prev=padi(topo.he_prev, E, N),
        he_cell=padi(topo.he_cell, E, C),
        he_previ=padi(topo.he_previ, E, E),
        he_margin=padb(margin, E),
        he_wall=padi(topo.he_wall, E, W),
        he_side=padi(topo.he_side, E, 0),
        he_mask=padb(np.ones(m, bool), E),
        cell_mask=padb(np.ones(c, bool), C),
        cell_ref=padi(topo.he_node[topo.offsets[:-1]], C, N),
        wall_cells=wc,
        wall_mask=padb(np.ones(w, bool), W),
        wall_type=padi(t.wall_type_array(), W, 0),
        colour_nodes=colour_nodes,
        col_corners=col_corners,
        col_corner_rank=col_corner_rank,
        col_corner_cell=col_corner_cell,
        col_corner_prev=col_corner_prev,
        col_corner_next=col_corner_next,
        col_corner_mprev=col_corner_mprev,
        col_corner_mnext=col_corner_mnext,
        col_pair_rank=col_pair_rank,
        col_pair_a1=col_pair_a1,
        col_pair_a2=col_pair_a2,
        col_pair_u=col_pair_u,
        col_pair_v=col_pair_v,
        col_pair_free1=col_pair_free1,
        col_pair_free2=col_pair_free2,
        colour_margin=colour_margin,
        n_colours=np.asarray(G, np.int32),
        margin_hes=margin_hes,
        out_prev=out_prev,
        out_next=out_next,
    )
    data = dict(
        pos=pos,
        he_stiffness=padf(he_stiff, E, np.nan),
        he_base_length=padf(he_base, E, np.nan),
        target_area=padf(t.cell["target_area"], C, 1.0),
        target_length=padf(t.cell["target_length"], C),
        lambda_length=padf(t.cell["lambda_length"], C),
        wall_stiffness=padf(t.cell["wall_stiffness"], C, 1.0),
        cell_type=padi(t.cell["cell_type"], C, 0),
        chem=padf(t.chem, C),
        wall_chem=wchem,
        ref_area=ref_area,
        time=np.asarray(t.time, fdt),
        step=np.asarray(t.step, np.int32),
    )
    if device:
        # One transfer of every array, with no device program: jnp.asarray of a new shape
        # compiles a small conversion program, ~45 of them per capacity level.
        graph, data = jax.device_put((graph, data))
    return TissueState(Graph(**graph), Data(**data))


def unpack_into(data: Data, t: Tissue) -> Tissue:
    """Copy a state's :class:`Data` (positions, chemicals, target areas, transporters, wall
    element base lengths and stiffnesses, dilution reference areas, time) back into the host
    tissue it was packed from (same topology). ``data`` may hold numpy arrays (fetched)."""
    n, c = t.n_nodes, t.n_cells
    # Convert whole arrays, then slice in numpy: slicing a jax array to a new length would
    # compile a new slice program for every tissue size.
    t.pos = np.array(data.pos, np.float64)[:n]
    t.chem = np.array(data.chem, np.float64)[:c]
    t.cell["target_area"] = np.array(data.target_area, np.float64)[:c]
    if t.n_wall_chem:
        wchem = np.asarray(data.wall_chem, np.float64)
        for w, k in enumerate(t.topology.wall_keys):
            t.wall_state[k] = wchem[w].copy()
    m = len(t.topology.he_node)
    stiff = np.asarray(data.he_stiffness, np.float64)[:m]
    base = np.asarray(data.he_base_length, np.float64)[:m]
    if t.elements or not (np.isnan(stiff).all() and np.isnan(base).all()):
        t.set_element_arrays(stiff, base)
    ref = np.array(data.ref_area, np.float64)[:c]
    if t.ref_area is not None or not np.isnan(ref).all():
        t.ref_area = ref
    t.time = float(data.time)
    return t
