"""The Dask side of a screen: the client for ``--scheduler`` (:func:`_client_for`), and local
workers pinned to CPU cores (``jaxleaf screen --scheduler local:N``) sharing the persistent
compilation cache.

Why pin: on the 2-core CPU of benchmarks/README.md a map batch of 8 Fig. 2A members grown to
128 cells ran in 29.4 s pinned to one core (``taskset``) against 38.6 s free to use both, and two
processes of 4 members each, pinned to different cores, finished in 20.4 s against 28.9 s
unpinned. Our reading (not profiled): JAX's dispatch thread and XLA's worker threads hand work
to each other on every small kernel, cheaply on one core and not across cores, and two unpinned
processes also contend for both cores. (XLA's ``--xla_cpu_multi_thread_eigen=false`` flags made
no difference: 38.4 s.) Large single tissues are the exception: a 1024-cell run was slower pinned,
so ``jaxleaf run`` is never pinned.
"""

from __future__ import annotations

import os

from distributed.diagnostics.plugin import WorkerPlugin

from .devices import _usable_cores, local_workers


def pin_process(cores) -> set | None:
    """Restrict every thread of this process to ``cores`` (threads started later inherit it).

    Returns the new affinity, or ``None`` where the OS has no ``sched_setaffinity`` (macOS,
    Windows): nothing is changed there.
    """
    if not hasattr(os, "sched_setaffinity"):
        return None
    cores = set(cores)
    try:
        tids = [int(t) for t in os.listdir("/proc/self/task")]
    except OSError:
        tids = [0]
    for tid in tids:
        try:
            os.sched_setaffinity(tid, cores)
        except OSError:  # a thread that ended meanwhile
            pass
    return set(os.sched_getaffinity(0))


def cache_setting() -> str | None:
    """This process's JAX persistent compilation cache directory (``None``: off)."""
    import jax

    return jax.config.jax_compilation_cache_dir


class WorkerSetup(WorkerPlugin):
    """Set up local worker ``k`` (a LocalCluster names its workers 0, 1, ...): pin it to
    ``cores[k % len(cores)]`` (``cores`` ``None``: leave it free), and switch on JAX's persistent
    compilation cache in ``cache_dir`` (the client's, so workers reuse each other's and earlier
    runs' programs; ``None``: none)."""

    name = "jaxleaf-worker-setup"

    def __init__(self, cores=None, cache_dir: str | None = None):
        self.cores = None if cores is None else list(cores)
        self.cache_dir = cache_dir

    def setup(self, worker):
        if self.cores:
            k = int(worker.name) if str(worker.name).isdigit() else 0
            pin_process([self.cores[k % len(self.cores)]])
        if self.cache_dir:
            import jax

            jax.config.update("jax_compilation_cache_dir", self.cache_dir)
            jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)


def worker_count(client) -> int | None:
    """Tasks ``client``'s cluster runs at once: the sum of its workers' threads (a ``local:N``
    cluster: N workers of one thread), counted now; ``None`` when no worker has connected yet
    (an adaptive cluster before it scales up) or the scheduler cannot say."""
    try:
        n = sum(int(v) for v in client.nthreads().values())
    except Exception:  # noqa: BLE001  (an unreachable scheduler fails later, with its own error)
        return None
    return n or None


def _client_for(scheduler, pin: bool = True, cache_dir: str | None = None):
    """``(client, cluster)`` for ``scheduler`` (``cluster`` only when started here, to close).
    Local workers are pinned (``pin``) and use ``cache_dir`` (default: this process's JAX
    persistent cache, which the CLI switches on) for compiled programs."""
    from dask.distributed import Client, LocalCluster

    if scheduler is None:
        return None, None
    if not isinstance(scheduler, str):
        return scheduler, None  # a Client
    n = local_workers(scheduler)
    if n is not None:
        cores = _usable_cores()
        cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True,
                               host="127.0.0.1", dashboard_address=None)
        client = Client(cluster)
        # one worker per core: more workers than cores would share cores anyway
        pinned = pin and n <= len(cores) and hasattr(os, "sched_setaffinity")
        cache = cache_dir or cache_setting()  # the CLI's cache, if on
        if pinned or cache:
            client.register_plugin(WorkerSetup(cores if pinned else None, cache or None))
        return client, cluster
    return Client(scheduler), None


__all__ = ["WorkerSetup", "cache_setting", "pin_process", "worker_count"]
