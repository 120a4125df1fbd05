"""Exported grow loops: a new process calls each capacity level's serialised program instead of
tracing and lowering :func:`jaxleaf.mechanics.loop.grow_loop` again (single runs,
:func:`grow_loop`) or the batched loop of :class:`jaxleaf.BatchSimulation` (:func:`batch_call`:
one program per capacity level, batch width and mode, on one device).

A new process traces and lowers the device growth loop once per capacity level before JAX's
persistent compilation cache can answer (~1.2 s a level on a 2-core CPU, 7 levels to 256 cells;
``benchmarks/README.md``, "Exported grow loops"). With the persistent cache on
(``jax_compilation_cache_dir`` set, as ``jaxleaf run`` does), :func:`grow_loop` (the engine's
signature) looks the level's program up in
``<cache dir>/jaxleaf-exports/<source hash>/<key>.jaxexp``, a ``jax.export`` module
(StableHLO), and calls it; a missing one is exported (traced once, as jit would) and written
atomically. The called module's XLA compilation still goes through the
persistent cache. Inputs are passed as a flat leaf list (jaxleaf's modules need no pytree
serialisation); the output's NamedTuples are registered for serialisation.

Key: sha256 of the jaxleaf source (every ``jaxleaf/**/*.py``, path and bytes), the jax, jaxlib
and equinox versions, the device platform and kind, the JAX flags that change a trace, the static
arguments (``ham`` and the keywords) by repr, the tree structure of the traced arguments (which
holds the static fields of ``state``, ``rule`` and ``params``) and every leaf's shape, dtype and
weak type.

Never a wrong program: the export path is taken only when every node type of the arguments and of
``ham`` comes from jaxleaf (hashed), equinox or jax (versioned) and no repr in the key shows an
object address (a user's own rule class or a closure falls back to jit). A file that cannot be
read, whose avals differ, or whose call fails to compile is replaced by a new export (or jit
runs); the engine's jitted ``grow_loop`` runs whenever the cache is off.

Housekeeping: the first process that uses the folder deletes the modules of every other jaxleaf
source (the sibling folders named by a sha256, and the flat ``*.jaxexp`` files of the layout
before them; nothing else), so that edits and upgrades do not pile up modules no process can use
again (:func:`module_dir`). Off switch: ``JAXLEAF_EXPORT=0`` (``jaxleaf screen
--no-export-cache`` sets it) runs the jitted programs and touches no module; the persistent XLA
cache is unaffected.
"""

from __future__ import annotations

import functools
import hashlib
import importlib.util
import os
import re
import shutil
import time
from pathlib import Path

import jax
import jax.export

from . import loop as _loop

_SAFE = {"jaxleaf", "jax", "jaxlib", "equinox", "numpy", "builtins"}
_FLAGS = ("jax_enable_x64", "jax_default_prng_impl", "jax_threefry_partitionable",
          "jax_numpy_rank_promotion", "jax_numpy_dtype_promotion", "jax_default_matmul_precision")
_keys: dict = {}  # (treedef, avals, ham, static) -> program_key(...)
_programs: dict = {}  # (key, device) -> jitted call of the exported module, or None (use jit)
#: counters (tests, benchmarks): programs exported, read from files, run by plain jit
stats = {"exported": 0, "loaded": 0, "jit": 0}
#: the same for the batched loop (:func:`batch_call`)
batch_stats = {"exported": 0, "loaded": 0, "jit": 0}
#: wall seconds spent making programs callable: ``read_s`` reading and deserialising modules,
#: ``first_s`` their first calls (the XLA compile or persistent-cache load, and one run);
#: ``export_s`` exporting missing ones (benchmarks/screen_warm.py reads them)
times = {"read_s": 0.0, "first_s": 0.0, "export_s": 0.0}
#: ``JAXLEAF_EXPORT`` values
_OFF, _ON = ("0", "false", "no", "off"), ("", "1", "true", "yes", "on")
_HEX64 = re.compile(r"[0-9a-f]{64}")
_pruned: list = []  # the root folders pruned by this process

for _t in (_loop.LoopOut, _loop.Partial):
    try:
        jax.export.register_namedtuple_serialization(_t, serialized_name=f"jaxleaf.{_t.__name__}")
    except ValueError:  # already registered (a reloaded module)
        pass


@functools.cache
def _can_serialise() -> bool:
    return importlib.util.find_spec("flatbuffers") is not None


def enabled() -> bool:
    """``False`` when the environment says ``JAXLEAF_EXPORT=0`` (also ``false``, ``no``,
    ``off``); unset, empty or ``1`` (``true``, ``yes``, ``on``): ``True``. Any other value raises
    ``ValueError`` (one line: nothing is guessed)."""
    v = os.environ.get("JAXLEAF_EXPORT", "").strip().lower()
    if v in _OFF:
        return False
    if v in _ON:
        return True
    raise ValueError(f"JAXLEAF_EXPORT={os.environ['JAXLEAF_EXPORT']!r}: allowed: 0 (exported "
                     "grow loops off) or 1 (on, the default)")


def export_dir() -> Path | None:
    """``<persistent cache dir>/jaxleaf-exports``, or ``None`` when the cache is off, the user
    switched exports off (:func:`enabled`), or JAX cannot serialise (without ``flatbuffers``
    every process would export again, slower than jit)."""
    d = jax.config.jax_compilation_cache_dir
    if not d or not enabled() or not _can_serialise():
        return None
    return Path(d) / "jaxleaf-exports"


def prune(root: Path, keep: str) -> list:
    """Delete the modules of other jaxleaf sources under ``root``: every sub-folder named by a
    sha256 other than ``keep``, and the flat ``*.jaxexp`` files (and their temporaries) of the
    layout before the per-source folders. Anything else is left alone; errors (a folder another
    process is deleting, a read-only cache) are ignored. Returns the paths deleted."""
    gone = []
    try:
        entries = list(root.iterdir())
    except OSError:
        return gone
    for e in entries:
        try:
            if e.is_dir() and not e.is_symlink():
                if e.name != keep and _HEX64.fullmatch(e.name):
                    shutil.rmtree(e, ignore_errors=True)
                    gone.append(e)
            elif e.is_file() and (e.name.endswith(".jaxexp") or ".jaxexp." in e.name):
                e.unlink(missing_ok=True)
                gone.append(e)
        except OSError:
            pass
    return gone


def module_dir() -> Path | None:
    """This source's module folder, ``export_dir() / source_hash()`` (``None`` when off); the
    first call in a process for a root prunes the other sources' modules (:func:`prune`)."""
    root = export_dir()
    if root is None:
        return None
    if root not in _pruned:
        _pruned.append(root)
        prune(root, source_hash())
    return root / source_hash()


_source: list = []


def source_hash() -> str:
    """sha256 over every ``.py`` file of the jaxleaf package (relative path and bytes)."""
    if not _source:
        root = Path(__file__).resolve().parents[1]  # the jaxleaf package, every layer
        h = hashlib.sha256()
        for p in sorted(root.rglob("*.py")):
            h.update(p.relative_to(root).as_posix().encode() + b"\0" + p.read_bytes() + b"\0")
        _source.append(h.hexdigest())
    return _source[0]


def _node_types(td) -> list:
    nd = td.node_data()
    out = [] if nd is None else [nd[0]]
    for ch in td.children():
        out += _node_types(ch)
    return out


def program_key(ham, static: dict, treedef, avals, tag: str = "grow_loop") -> str | None:
    """The key of a program (module docstring), or ``None`` when it cannot be trusted. ``tag``
    names the function exported (``grow_loop``, ``batch``)."""
    import equinox
    import jaxlib

    types = _node_types(treedef) + _node_types(jax.tree_util.tree_structure(ham)) + [type(ham)]
    if any(t.__module__.split(".")[0] not in _SAFE for t in types):
        return None
    dev = jax.devices()[0]
    parts = [tag, source_hash(), jax.__version__, jaxlib.__version__, equinox.__version__,
             dev.platform, dev.device_kind]
    parts += [f"{f}={getattr(jax.config, f, None)}" for f in _FLAGS]
    parts += [repr(ham), repr(sorted(static.items())), str(treedef)]
    parts += [f"{a.str_short()}{'w' if a.weak_type else ''}" for a in avals]
    text = "\n".join(parts)
    if " at 0x" in text:  # an object's address: not the same object in another process
        return None
    return hashlib.sha256(text.encode()).hexdigest()


def _read(path: Path, avals):
    try:
        exp = jax.export.deserialize(bytearray(path.read_bytes()))
    except Exception:  # missing, truncated, corrupt, another JAX's format
        return None
    same = len(exp.in_avals) == len(avals) and all(
        (a.shape, a.dtype) == (b.shape, b.dtype) for a, b in zip(exp.in_avals, avals))
    return exp if same else None


def _export(path: Path, fn, ham, static, treedef, avals):
    def flat(*leaves):
        first, *rest = jax.tree_util.tree_unflatten(treedef, leaves)
        return fn(first, ham, *rest, **static)

    specs = [jax.ShapeDtypeStruct(a.shape, a.dtype, weak_type=a.weak_type) for a in avals]
    exp = jax.export.export(jax.jit(flat))(*specs)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
        tmp.write_bytes(exp.serialize())
        os.replace(tmp, path)
    except Exception:  # read-only or full cache dir, no flatbuffers: this process still uses it
        pass
    return exp


def _signature(leaves) -> tuple:
    """What :func:`jax.typeof` of every leaf would say (shape, dtype, weak type) without making
    ``ShapedArray``s: ~5x cheaper for a batch's ~60 leaves, on every call. A leaf without a
    dtype (a Python scalar) is given by its aval."""
    return tuple((x.shape, x.dtype, getattr(x, "weak_type", False)) if hasattr(x, "dtype")
                 else jax.typeof(x) for x in leaves)


def _call(fn, tag: str, counters: dict, args: tuple, ham, static: dict):
    """``fn(args[0], ham, *args[1:], **static)`` (``fn`` jitted with ``ham`` and ``static``
    static), through the exported program of its key when the cache is on and the key can be
    trusted (module docstring), else ``fn`` itself. ``counters``: :data:`stats` or
    :data:`batch_stats`."""
    d = module_dir()
    k = avals = None
    if d is not None:
        leaves, treedef = jax.tree_util.tree_flatten(args)
        memo = (tag, treedef, _signature(leaves), ham, tuple(sorted(static.items())))
        if memo not in _keys:  # (the key's strings and hash cost ~1 ms a call)
            avals = [jax.typeof(x) for x in leaves]
            _keys[memo] = program_key(ham, static, treedef, avals, tag)
        k = _keys[memo]
    prog = None
    if k is not None:
        # the program's inputs are placed on the first array's device: a fixed input sharding,
        # so that committed and uncommitted leaves (an earlier call's outputs, a new pack) share
        # a compile
        arr = next((x for x in leaves if isinstance(x, jax.Array)), None)
        dev = next(iter(arr.devices())) if arr is not None else jax.devices()[0]
        prog = _programs.get((k, dev), 0)
    if prog is None:
        counters["jit"] += 1
        return fn(args[0], ham, *args[1:], **static)
    if prog:
        return prog(*leaves)
    if avals is None:
        avals = [jax.typeof(x) for x in leaves]
    path = d / f"{k}.jaxexp"
    for attempt in ("read", "export"):
        try:
            t0 = time.perf_counter()
            exp = (_read(path, avals) if attempt == "read"
                   else _export(path, fn, ham, static, treedef, avals))
            t1 = time.perf_counter()
            times["read_s" if attempt == "read" else "export_s"] += t1 - t0
            if exp is None:
                continue
            prog = jax.jit(exp.call, in_shardings=jax.sharding.SingleDeviceSharding(dev))
            out = prog(*leaves)  # compiles (or loads from the persistent cache)
            jax.block_until_ready(out)
            times["first_s"] += time.perf_counter() - t1
        except Exception:
            continue
        counters["loaded" if attempt == "read" else "exported"] += 1
        _programs[(k, dev)] = prog
        return out
    _programs[(k, dev)] = None
    counters["jit"] += 1
    return fn(args[0], ham, *args[1:], **static)


def grow_loop(state, ham, rule, params, key, *rest, **static):
    """:func:`jaxleaf.mechanics.loop.grow_loop`, through an exported program when the persistent
    cache is on (module docstring); the same results bit for bit (tested)."""
    # _loop.grow_loop looked up per call: tests count its traces by patching the module
    return _call(_loop.grow_loop, "grow_loop", stats, (state, rule, params, key) + rest, ham,
                 static)


def batch_call(fn, states, ham, *rest, mesh=None, **static):
    """A batched grow loop ``fn(states, ham, *rest, mesh=mesh, **static)``
    (:func:`jaxleaf.mechanics.batch._loop_batch`) through its exported program, as
    :func:`grow_loop`; on several devices (``mesh`` not ``None``) always ``fn`` itself (a module
    exported for one device count and mesh would need them again at the call)."""
    if mesh is not None:
        batch_stats["jit"] += 1
        return fn(states, ham, *rest, mesh=mesh, **static)
    return _call(fn, "batch", batch_stats, (states,) + rest, ham, dict(static, mesh=None))
