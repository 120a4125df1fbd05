"""Per-call costs of moving a batch's leaves between numpy and the CPU device, as a warm screen
worker does (benchmarks/README.md, "A warm worker's host work"):

    python benchmarks/host_transfers.py [--out results/host_transfers.jsonl]

A batch-like list of 47 leaves (16 rows: 20 float64, 20 int32, 7 bool) is timed, each the median
of 5 repeats of the mean over 200 calls (ms): a jitted call given the numpy leaves as they are
(the C++ call path places them) or given device arrays; one ``jax.device_put`` of the list;
a call whose 12 outputs are then fetched by ``jax.device_get`` of the tuple or by ``np.asarray``
per leaf, against the call and a wait alone; the exported call's memo key built from
``jax.typeof`` of 53 leaves against (shape, dtype, weak type). One JSON line with the machine
and the 1-minute load average.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np


def _ms(fn, n=200, repeat=5) -> float:
    fn()
    runs = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        for _ in range(n):
            fn()
        runs.append((time.perf_counter() - t0) / n * 1e3)
    return round(statistics.median(runs), 4)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out")
    a = p.parse_args(argv)
    jax.config.update("jax_enable_x64", True)
    sh = jax.sharding.SingleDeviceSharding(jax.devices()[0])
    rng = np.random.default_rng(0)
    leaves = ([rng.random((16, 256)) for _ in range(20)]
              + [np.arange(16 * 256, dtype=np.int32).reshape(16, 256) for _ in range(20)]
              + [np.zeros((16, 256), bool) for _ in range(7)])
    dev = jax.device_put(leaves, sh)
    f = jax.jit(lambda *xs: xs[0].sum() + xs[25].sum(), in_shardings=sh)
    g = jax.jit(lambda *xs: tuple(x + 1 for x in xs[:12]), in_shardings=sh)
    memo_leaves = leaves[:30] + [jnp.zeros((16,)) for _ in range(20)] + [np.int32(3)] * 3
    load0 = os.getloadavg()[0]
    row = {
        "call_numpy_leaves_ms": _ms(lambda: f(*leaves).block_until_ready()),
        "call_device_leaves_ms": _ms(lambda: f(*dev).block_until_ready()),
        "device_put_list_ms": _ms(lambda: jax.block_until_ready(jax.device_put(leaves, sh))),
        "call_then_wait_ms": _ms(lambda: jax.block_until_ready(g(*leaves))),
        "call_then_device_get_ms": _ms(lambda: jax.device_get(g(*leaves))),
        "call_then_np_asarray_ms": _ms(lambda: [np.asarray(x) for x in g(*leaves)]),
        "memo_typeof_ms": _ms(lambda: hash(tuple(jax.typeof(x) for x in memo_leaves))),
        "memo_signature_ms": _ms(lambda: hash(tuple(
            (x.shape, x.dtype, getattr(x, "weak_type", False)) for x in memo_leaves))),
        "leaves": len(leaves), "machine": f"{platform.machine()} {os.cpu_count()} cores",
        "jax": jax.__version__, "load_before": round(load0, 2),
        "load_after": round(os.getloadavg()[0], 2), "run": time.strftime("%Y-%m-%dT%H:%M:%S"),
        "command": "python benchmarks/host_transfers.py",
    }
    line = json.dumps(row)
    print(line)
    if a.out:
        with open(a.out, "a") as fh:
            fh.write(line + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
