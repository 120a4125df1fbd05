"""Bit-for-bit comparison of short wall-element runs between this tree and another jaxleaf source
tree (e.g. a frozen main), for changes meant to leave results unchanged that
tests/mechanics/test_bitwise.py does not cover (its references run the classic springs).

    git -C . archive e8126df src | tar -x -C /tmp/base
    PYTHONPATH=src python benchmarks/bitwise_against.py /tmp/base/src e8126df

(the second argument names the other tree in the record: an archive has no git metadata).

Each tree runs, in its own process, a 2x2 grid (``sub`` 4) with effects area, wall_elements,
growth, division, yielding for 6 steps (``max_sweeps`` 50, seed 3) under each
``mechanics.element_rule``; the final positions, element stiffnesses and base lengths are
compared with ``np.array_equal`` (NaN equal); there the element formula applies only where
the division rule set a stiffness, so configs/tutorial1c.toml (every element a stiffness) runs
too. One jsonl line per run goes to
``benchmarks/results/bitwise_against.jsonl`` (machine, load, commits, equal or not).
"""

from __future__ import annotations

import json
import os
import platform
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
RULES = ("per_element", "virtualleaf_corner")
STEPS = 6
#: and configs/tutorial1c.toml (element stiffnesses set every housekeeping, so the element
#: formula applies on every element) for this many steps
T1C_STEPS = 20


def _run(out: str) -> None:
    import jaxleaf as jl

    jl.enable_x64()
    res = {}
    for rule in RULES:
        sc = jl.load_scene({
            "tissue": {"start": "grid", "nx": 2, "ny": 2, "size": 20.0, "sub": 4},
            "effects": {"enabled": ["area", "wall_elements", "growth", "division", "yielding"]},
            "mechanics": {"element_rule": rule, "max_sweeps": 50},
            "growth": {"rel_cell_div_threshold": 1.0}, "run": {"steps": STEPS, "seed": 3}})
        sim = sc.simulation()
        for _ in range(STEPS):
            sim.step()
        t = sim.tissue
        stiff, base = t.element_arrays()
        res.update({f"{rule}_pos": t.pos, f"{rule}_stiff": stiff, f"{rule}_base": base,
                    f"{rule}_cells": np.array([t.n_cells])})
    sc = jl.load_scene(HERE.parent / "configs" / "tutorial1c.toml",
                       sets=[f"run.steps={T1C_STEPS}"])
    t = jl.run(sc, progress=False, render=False).tissue
    stiff, base = t.element_arrays()
    res.update({"tutorial1c_pos": t.pos, "tutorial1c_stiff": stiff, "tutorial1c_base": base,
                "tutorial1c_cells": np.array([t.n_cells])})
    np.savez(out, **res)


def _commit(src: Path) -> str:
    try:
        return subprocess.run(["git", "-C", str(src), "rev-parse", "--short", "HEAD"],
                              capture_output=True, text=True, check=True).stdout.strip()
    except (subprocess.CalledProcessError, OSError):
        return "unknown (not a git checkout)"


def main(argv) -> int:
    if len(argv) == 2 and argv[0] == "--run":
        _run(argv[1])
        return 0
    if len(argv) not in (1, 2):
        print(__doc__)
        return 2
    base = Path(argv[0]).resolve()
    label = argv[1] if len(argv) == 2 else _commit(base)
    here = (HERE.parent / "src").resolve()
    files = {}
    with tempfile.TemporaryDirectory() as d:
        for name, src in (("this", here), ("other", base)):
            files[name] = Path(d) / f"{name}.npz"
            env = dict(os.environ, PYTHONPATH=str(src))
            subprocess.run([sys.executable, __file__, "--run", str(files[name])], env=env,
                           check=True)
        a, b = np.load(files["this"]), np.load(files["other"])
        load = round(os.getloadavg()[0], 2)
        lines = []
        for rule in RULES + ("tutorial1c",):
            keys = [k for k in a.files if k.startswith(rule)]
            equal = all(np.array_equal(a[k], b[k], equal_nan=True) for k in keys)
            lines.append({"check": "wall_elements run bit-identical", "rule": rule,
                          "steps": T1C_STEPS if rule == "tutorial1c" else STEPS,
                          "cells": int(a[f"{rule}_cells"][0]),
                          "equal": bool(equal), "this_commit": _commit(HERE.parent),
                          "other_src": str(base), "other_commit": label,
                          "machine": f"{platform.machine()} {os.cpu_count()} cores",
                          "load_avg_1min": load})
    with open(HERE / "results" / "bitwise_against.jsonl", "a") as f:
        for rec in lines:
            f.write(json.dumps(rec) + "\n")
            print(json.dumps(rec))
    return 0 if all(r["equal"] for r in lines) else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
