"""Does a member's screen row depend on the batch it ran in? The same members run in batches of
several sizes, in this process, and their rows compared (wall times left out).

    python benchmarks/screen_batching.py [--cells 64] [--sizes 4,2,1] [--out results/FILE.jsonl]

The screen is the speed issue's Fig. 2A/B family (``configs/fig2a_stiff_margin.toml``): margin
stiffness 0.5 / 2 x seeds 1 / 2 (4 members), one cell -> ``--cells`` cells. Members of a batch
share one padded capacity, grown to the largest member's needs; up to e8126df the Metropolis
kernel's random draws were shaped by the capacity, so a member's row changed with the members
beside it (results/screen_batching.jsonl); since b349cda they are per node id and it should not
(tests/mechanics/test_padding_independence.py). One JSON line per batch size: its rows (cells,
convexity, steps per member), whether each member's row equals its row in the first (largest)
batch size, wall and CPU seconds, the load average.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "src"))
ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--cells", type=int, default=64)
    p.add_argument("--sizes", default="4,2,1", help="batch sizes, the first is the reference")
    p.add_argument("--out", help="append the JSON lines to this file")
    a = p.parse_args(argv)
    import jaxleaf

    jaxleaf.enable_x64()
    from jaxleaf.cli.main import enable_compilation_cache
    from jaxleaf.screening.run import screen
    from jaxleaf.screening.spec import load_screen

    enable_compilation_cache()
    cfg = os.path.join(ROOT, "configs", "fig2a_stiff_margin.toml")
    path = os.path.join(tempfile.mkdtemp(prefix="jaxleaf-batching-"), "s.toml")
    with open(path, "w") as f:
        f.write(f'[screen]\nscene = "{cfg}"\nseeds = [1, 2]\n[set]\n"run.max_cells" = '
                f'{a.cells}\n[parameters]\n"mechanics.rel_perimeter_stiffness" = [0.5, 2.0]\n'
                '[metrics]\nbuiltin = ["cells", "convexity"]\n')
    ref = None
    for bs in [int(x) for x in a.sizes.split(",")]:
        c0, t0 = time.process_time(), time.perf_counter()
        res = screen(load_screen(path, batch_size=bs), progress=False, plot=False)
        rows = [{k: v for k, v in r.items() if k != "wall_s"} for r in res.rows]
        ref = rows if ref is None else ref
        line = json.dumps({
            "batch_size": bs, "cells": a.cells, "wall_s": round(time.perf_counter() - t0, 2),
            "cpu_s": round(time.process_time() - c0, 2),
            "load_avg": [round(x, 2) for x in os.getloadavg()],
            "members": [{"member": r["member"], "seed": r["seed"],
                         "stiffness": r["mechanics.rel_perimeter_stiffness"], "cells": r["cells"],
                         "convexity": r["convexity"], "steps": r["steps"]} for r in rows],
            "same_as_first_size": [r == q for r, q in zip(rows, ref)],
            "command": "python benchmarks/screen_batching.py " + " ".join(
                sys.argv[1:] if argv is None else argv)})
        print(line, flush=True)
        if a.out:
            with open(a.out, "a") as f:
                f.write(line + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
