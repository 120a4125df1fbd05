"""Write the bit-for-bit reference states of tests/mechanics/test_bitwise.py (issue #18).

The files beside this script were produced by running it on CPU, float64::

    PYTHONPATH=src .venv/bin/python tests/data/bitwise/make_reference.py [NAME ...]

``fig4.npz`` at commit c1a8e3e (main, before the scene/runner/chemistry modules were split);
``fig2a.npz`` again at b349cda (branch rng-per-node, issue #15), whose Metropolis kernel draws
per colour id and per node id instead of over the padded colour tables: every random trajectory
changed there, so this run reaches 12 cells at another step. (Fig. 4 has no relaxation: its file
was unchanged by that commit.)

Each run goes through the public API (``jaxleaf.load_scene`` + ``jaxleaf.run``, no output
directory) with the overrides in :data:`RUNS`; :func:`final_state` turns the final tissue into
plain numpy arrays (node positions, cell rings, per-cell fields, chemicals, walls with their
wall-side transporters and types, wall elements, time, step). Rerun it only when a change of
behaviour is intended, and say so in the commit: the test's whole point is that refactoring
leaves these arrays bit-identical.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
CONFIGS = HERE.parents[2] / "configs"

#: name -> (scene file, ``sets`` for load_scene). Short runs: a few seconds each after compiling.
RUNS = {
    # Fig. 2A (stiff margin) from one cell until it has at least 12 cells (15 at step 317; 14
    # at step 311 before b349cda): growth, division, yielding and Metropolis relaxation. 12,
    # not 24: the tissue stays within its first device capacity (C = 16), so the run compiles
    # one step program (the one the demo scene's tests compile too) instead of two: ~15 s less
    # on a loaded 2-core CPU.
    "fig2a": ("fig2a_stiff_margin.toml", ["run.max_cells=12"]),
    # Fig. 4 (venation on the static 293-cell leaf): 4 chemistry steps of rd_dt = 100.
    "fig4": ("fig4_venation.toml", ["run.steps=4"]),
}


def run_scene(name: str):
    """Run :data:`RUNS` ``[name]`` through the public API; returns the final :class:`Tissue`."""
    import jaxleaf as jl

    jl.enable_x64()
    file, sets = RUNS[name]
    scene = jl.load_scene(CONFIGS / file, sets=sets)
    return jl.run(scene, progress=False, render=False).tissue


def final_state(tissue) -> dict:
    """The state of a tissue as ``{name: numpy array}``, in a fixed order of walls (sorted keys).

    Shapes: ``pos`` (N, 2); ``ring_offsets`` (C+1,), ``ring_nodes`` (sum of ring lengths,);
    ``cell_<field>`` (C,); ``chem`` (C, n_chem); ``wall_keys`` (W, 3) int64 and ``wall_state``
    (W, 2, n_wall_chem) over the walls that carry state, ``wall_type_keys``/``wall_type`` likewise;
    ``element_keys`` (E, 2), ``element_values`` (E, 2) (stiffness, base length); scalars ``time``,
    ``step``, ``base_area``; ``colour`` (N,) the checkerboard node colours.
    """
    lens = np.array([len(r) for r in tissue.cells], np.int64)
    offsets = np.concatenate([[0], np.cumsum(lens)]).astype(np.int64)
    out = {
        "pos": np.asarray(tissue.pos),
        "node_fixed": np.asarray(tissue.node_fixed),
        "ring_offsets": offsets,
        "ring_nodes": np.array([i for r in tissue.cells for i in r], np.int64),
        "chem": np.asarray(tissue.chem),
        "chem_names": np.array(list(tissue.chem_names), dtype=np.str_),
        "wall_chem_names": np.array(list(tissue.wall_chem_names), dtype=np.str_),
        "time": np.float64(tissue.time),
        "step": np.int64(tissue.step),
        "base_area": np.float64(tissue.base_area),
        "colour": np.asarray(tissue.colour),
    }
    for k in sorted(tissue.cell):
        out[f"cell_{k}"] = np.asarray(tissue.cell[k])
    nw = len(tissue.wall_chem_names)
    keys = sorted(tissue.wall_state)
    out["wall_keys"] = np.array(keys, np.int64).reshape(len(keys), 3)
    out["wall_state"] = np.array([tissue.wall_state[k] for k in keys],
                                 np.float64).reshape(len(keys), 2, nw)
    tkeys = sorted(tissue.wall_type)
    out["wall_type_keys"] = np.array(tkeys, np.int64).reshape(-1, 3)
    out["wall_type"] = np.array([tissue.wall_type[k] for k in tkeys], np.int64)
    ekeys = sorted(tissue.elements or {})
    out["element_keys"] = np.array(ekeys, np.int64).reshape(-1, 2)
    out["element_values"] = np.array([tissue.elements[k] for k in ekeys],
                                     np.float64).reshape(-1, 2)
    return out


def main(names=None) -> None:
    for name in names or RUNS:
        state = final_state(run_scene(name))
        np.savez_compressed(HERE / f"{name}.npz", **state)
        print(f"{name}: step {int(state['step'])}, {len(state['ring_offsets']) - 1} cells, "
              f"{len(state['pos'])} nodes -> {HERE / (name + '.npz')}")


if __name__ == "__main__":
    main(sys.argv[1:])
