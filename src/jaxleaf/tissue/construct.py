"""Built-in starting tissues: VirtualLeaf's one-cell start, a rectangle, grids and hex tissues."""

from __future__ import annotations

import numpy as np

from .tissue import Tissue

#: VirtualLeaf's edge rest length L_T: half the chord... of the 10-node decagon of radius 10
#: (chord = 2 * 10 * sin(pi / 10) = 6.18034; VirtualLeaf uses half of it).
DEFAULT_EDGE_REST_LENGTH = 3.09017


def one_cell(n: int = 10, radius: float = 10.0, **kw) -> Tissue:
    """VirtualLeaf's start: one regular ``n``-gon of ``radius``, counter-clockwise.

    The chord of the default decagon is 6.18034, so VirtualLeaf's edge rest length is 3.09017.
    """
    t = np.arange(n) * 2 * np.pi / n
    pos = radius * np.stack([np.cos(t), np.sin(t)], axis=1)
    return Tissue(pos=pos, cells=[list(range(n))], **kw)


def rectangle(width: float = 2.0, height: float = 1.0, nx: int = 1, ny: int = 1, **kw) -> Tissue:
    """One rectangular cell ``width x height`` with ``nx``/``ny`` nodes per side segment count.

    ``nx`` and ``ny`` are the number of elements along the horizontal and vertical sides.
    """
    xs = np.linspace(0, width, nx + 1)
    ys = np.linspace(0, height, ny + 1)
    pts = [(x, 0.0) for x in xs[:-1]]
    pts += [(width, y) for y in ys[:-1]]
    pts += [(x, height) for x in xs[::-1][:-1]]
    pts += [(0.0, y) for y in ys[::-1][:-1]]
    pos = np.array(pts, float) - [width / 2, height / 2]
    return Tissue(pos=pos, cells=[list(range(len(pts)))], **kw)


def grid(nx: int = 3, ny: int = 3, size: float = 10.0, sub: int = 1, **kw) -> Tissue:
    """An ``nx x ny`` grid of square cells of side ``size``; each side split into ``sub``
    elements."""
    n1x, n1y = nx * sub + 1, ny * sub + 1
    gx, gy = np.meshgrid(np.arange(n1x) * size / sub, np.arange(n1y) * size / sub, indexing="xy")
    pos_all = np.stack([gx.ravel(), gy.ravel()], axis=1)

    def nid(i, j):  # i along x, j along y
        return j * n1x + i

    cells = []
    for cj in range(ny):
        for ci in range(nx):
            i0, j0 = ci * sub, cj * sub
            ring = [nid(i0 + k, j0) for k in range(sub)]
            ring += [nid(i0 + sub, j0 + k) for k in range(sub)]
            ring += [nid(i0 + sub - k, j0 + sub) for k in range(sub)]
            ring += [nid(i0, j0 + sub - k) for k in range(sub)]
            cells.append(ring)
    used = np.unique(np.concatenate([np.asarray(r) for r in cells]))
    remap = -np.ones(len(pos_all), int)
    remap[used] = np.arange(len(used))
    cells = [[int(remap[i]) for i in r] for r in cells]
    pos = pos_all[used] - pos_all[used].mean(axis=0)
    return Tissue(pos=pos, cells=cells, **kw)


def hex_tissue(nx: int = 4, ny: int = 4, radius: float = 10.0, **kw) -> Tissue:
    """An ``nx x ny`` patch of regular hexagons (pointy-top) sharing nodes."""
    w = np.sqrt(3) * radius
    index, pos, cells = {}, [], []

    def node(p):
        k = (round(p[0] * 1e6), round(p[1] * 1e6))
        if k not in index:
            index[k] = len(pos)
            pos.append(p)
        return index[k]

    for j in range(ny):
        for i in range(nx):
            cx = i * w + (j % 2) * w / 2
            cy = j * 1.5 * radius
            ring = []
            for k in range(6):
                a = np.pi / 6 + k * np.pi / 3
                ring.append(node((cx + radius * np.cos(a), cy + radius * np.sin(a))))
            cells.append(ring)
    pos = np.asarray(pos)
    return Tissue(pos=pos - pos.mean(axis=0), cells=cells, **kw)


def random_tissue(seed: int = 0, n: int = 12, radius: float = 30.0, **kw) -> Tissue:
    """A seeded random tissue: a hex patch with jittered interior-free node positions.

    Used by fuzz tests. Node jitter is small enough that polygons stay simple.
    """
    rng = np.random.default_rng(seed)
    side = max(2, int(np.ceil(np.sqrt(n))))
    t = hex_tissue(side, side, radius=radius / side)
    t.pos = t.pos + rng.uniform(-0.15, 0.15, t.pos.shape) * (radius / side)
    t.cell["target_area"] = t.areas() * rng.uniform(0.8, 1.2, t.n_cells)
    t.base_area = float(np.mean(t.areas()))
    return t
