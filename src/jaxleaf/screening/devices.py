"""Where a screen's members run on this machine: the usable cores, one XLA CPU device per core
(:func:`use_host_devices`, for a batch sharded over the cores in one process) and the
``--scheduler local[:N]`` worker count. Nothing here imports Dask or starts JAX's backends: the
CLI calls these before JAX starts them."""

from __future__ import annotations

import os


def _usable_cores() -> list:
    return (sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity")
            else list(range(os.cpu_count() or 1)))


HOST_DEVICES_FLAG = "--xla_force_host_platform_device_count"


def use_host_devices(n: int | None = None) -> int:
    """Ask XLA for ``n`` CPU devices (default: one per usable core), so that a batch on a CPU is
    sharded over the cores in this one process (:class:`jaxleaf.BatchSimulation`,
    :func:`jaxleaf.integrate_batch`: each device maps over its own members). Only possible before
    JAX starts its backends; leaves a device count the user set in ``XLA_FLAGS`` alone. Returns
    the count asked for, or 0 where nothing was changed. ``jaxleaf screen`` calls it when it runs
    the batches itself (no ``--scheduler``): measured in benchmarks/README.md."""
    flags = os.environ.get("XLA_FLAGS", "")
    n = len(_usable_cores()) if n is None else int(n)
    if n < 2 or HOST_DEVICES_FLAG in flags:
        return 0
    try:
        from jax._src import xla_bridge

        if getattr(xla_bridge, "_backends", None):  # started already: the flag would be ignored
            return 0
    except ImportError:
        return 0
    os.environ["XLA_FLAGS"] = f"{flags} {HOST_DEVICES_FLAG}={n}".strip()
    return n


def local_workers(scheduler: str) -> int | None:
    """Worker processes asked for by ``"local"`` (one per usable core) or ``"local:N"``;
    ``None`` for anything else (a scheduler address such as ``"localhost:8786"``). A bad N
    raises ``ValueError`` (one line)."""
    if scheduler != "local" and not scheduler.startswith("local:"):
        return None
    n = scheduler.partition(":")[2]
    if not n:
        return len(_usable_cores())
    if not (n.isdigit() and int(n) >= 1):
        raise ValueError(f"--scheduler: {scheduler!r}: allowed: local, local:N (N >= 1 worker "
                         "processes on this machine) or a Dask scheduler address tcp://HOST:PORT")
    return int(n)


__all__ = ["HOST_DEVICES_FLAG", "local_workers", "use_host_devices"]
