"""Compiled programs that outlive the process: JAX's persistent compilation cache plus stored programs.

Two layers, both in one cache directory:

- `xla/`: JAX's persistent compilation cache. XLA executables keyed by the lowered program itself (its
  StableHLO, the compiler options, the backend and jaxlib version), so a hit is always the same program.
- `programs/`: stagejax's stored programs. Tracing and lowering a solve costs seconds before XLA even
  starts, and the JAX cache cannot skip it (its key is the lowered program). A stored program is the
  lowered program serialised with `jax.export`, keyed by a fingerprint of everything that decides the
  program without tracing it: the shapes and dtypes of the array arguments, every non-array value the
  trace reads (the static structure, Python numbers, option objects), the code of the functions involved,
  the stagejax source and the versions of its libraries. Numbers held in arrays (vehicle data, targets,
  grid values) are arguments, not part of the key: one program serves every data file of one structure.
  Beside it lies its XLA executable (`.exe`, for one backend, device kind and host CPU, in
  stagejax/_executables.py), loaded directly: going through JAX's cache would lower the stored program
  again and hash it to find the same bytes. A program asked for with `quick=True` gets a quick-tier
  executable first, compiled at LLVM level 0, and its full one from a background worker
  (stagejax/_upgrade.py).
  Without a usable `.exe` the stored program is lowered and compiled (or found in `xla/`). Only an
  executable compiled in this process can be written (one JAX loaded from `xla/` serialises without its
  kernels), so a program whose key changed while its XLA program did not (a stagejax edit that leaves
  the program alone) keeps going through the lowering and `xla/` until that entry is pruned.

Functions count by their code, their defaults and closures, and, outside stagejax and its libraries
(whose source the key pins), by the values of the module globals they name; a user's class counts by its
methods and class constants. A structure holding anything else the fingerprint does not know (an open
file, an object of an unknown type) gets no stored program: it is traced on every run and still finds
its XLA executable in the JAX cache. What the fingerprint cannot see is state read through something it
does not follow (a global reached through an attribute of a module, say): code whose behaviour changes
that way between runs must run with the cache off.

The directory is `$STAGEJAX_CACHE_DIR`, else `$XDG_CACHE_HOME/stagejax`, else `~/.cache/stagejax`;
`STAGEJAX_CACHE_DIR=off` turns both layers off. An unwritable directory, a full disk or a corrupt entry
gives one warning and a run without that entry, never a failure or a different result.
"""

from __future__ import annotations

import collections
import contextlib
import dataclasses
import os
import pickle
import threading
import time
import warnings
import zlib
from collections.abc import Callable
from pathlib import Path

import equinox as eqx
import jax
import numpy as np

from . import _upgrade
from ._executables import (
    _executable_path,
    _read_executable,
    _write_executable,
    _xla_compile,
    host_tag,
    note_used,
)
from ._fingerprint import fingerprint
from ._shared_leaves import distinct_arrays

__all__ = [
    "cache_dir",
    "compile_program",
    "enable_cache",
    "memoized",
    "program_records",
    "recorded_programs",
    "CompiledProgram",
]

ENV = "STAGEJAX_CACHE_DIR"
# STAGEJAX_XLA_CACHE=off keeps the stored programs but leaves JAX's executable cache and the stored
# executables off in this process.
XLA_ENV = "STAGEJAX_XLA_CACHE"
# Programs kept in memory per process (each holds a loaded XLA executable).
_MEMORY_SIZE = 8
# Stored programs kept on disk: the oldest (by last use) go beyond this many. Each source change of
# stagejax or library upgrade makes new keys, so old entries would otherwise pile up.
_STORED_PROGRAMS = 200
# JAX's cache is pruned to this size when stagejax turns it on (oldest executables first). JAX's own
# size limit is not used: its eviction fails on entries written without one.
_XLA_CACHE_BYTES = 2 * 1024**3

_lock = threading.Lock()
_state: dict = {"dir": None, "checked": False, "warned": set(), "executables": False}
_memory: collections.OrderedDict = collections.OrderedDict()
_memo: collections.OrderedDict = collections.OrderedDict()
_recorders: list[list] = []


def cache_dir() -> Path | None:
    """The cache directory stagejax uses, or None when `STAGEJAX_CACHE_DIR=off`."""
    value = os.environ.get(ENV, "").strip()
    if value.lower() == "off":
        return None
    if value:
        return Path(value).expanduser()
    base = os.environ.get("XDG_CACHE_HOME", "").strip()
    return (Path(base) if base else Path.home() / ".cache") / "stagejax"


def _warn_once(what: str, message: str) -> None:
    if what not in _state["warned"]:
        _state["warned"].add(what)
        warnings.warn(f"stagejax cache: {message}", RuntimeWarning, stacklevel=3)


def enable_cache() -> Path | None:
    """Turn on JAX's persistent compilation cache in stagejax's cache directory (idempotent).

    A JAX cache directory the user configured (`JAX_COMPILATION_CACHE_DIR` or `jax.config`) is left as it
    is; stagejax's stored programs still go to its own directory.

    Returns:
        The cache directory in use, or None when the cache is off or the directory is not writable.
    """
    with _lock:
        if _state["checked"]:
            return _state["dir"]
        _state["checked"] = True
        path = cache_dir()
        if path is None:
            return None
        try:
            (path / "programs").mkdir(parents=True, exist_ok=True)
            (path / "xla").mkdir(parents=True, exist_ok=True)
            probe = path / "programs" / f".probe-{os.getpid()}"
            probe.write_bytes(b"ok")
            probe.unlink()
        except OSError as err:
            _warn_once("dir", f"{path} is not writable ({err}); running without the cache.")
            return None
        executables = os.environ.get(XLA_ENV, "").lower() != "off"
        _state["executables"] = executables
        if not jax.config.jax_compilation_cache_dir and executables:
            jax.config.update("jax_compilation_cache_dir", str(path / "xla"))
            # Every program is kept, however quick its compile: a stored program whose executable were
            # missing would be compiled again on every run, and loading beats even a short compile.
            jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
            _prune(path / "xla", _XLA_CACHE_BYTES)
            from jax._src import compilation_cache

            # JAX decides once per process whether its cache is in use; a compile before this call
            # (the user's own, say) would have decided "no".
            compilation_cache.reset_cache()
        _state["dir"] = path
        return path


def _prune(folder: Path, max_bytes: int) -> None:
    """Delete the least recently modified files of `folder` until it holds at most 3/4 of `max_bytes`."""
    try:
        files = [(f.stat().st_mtime, f.stat().st_size, f) for f in folder.iterdir() if f.is_file()]
    except OSError:
        return
    total = sum(size for _, size, _ in files)
    if total <= max_bytes:
        return
    for _, size, f in sorted(files, key=lambda item: item[0]):
        if total <= 0.75 * max_bytes:
            break
        f.unlink(missing_ok=True)
        total -= size


# -- programs ------------------------------------------------------------------------------------------


@dataclasses.dataclass
class CompiledProgram:
    """A compiled program for one structure of arguments; call it with arguments of that structure.

    Attributes:
        name: what it computes ("solve", "simulate", ...).
        source: "loaded" (stored program and XLA executable from the cache), "traced" (traced and
            lowered here, XLA executable from the cache), "recompiled" (stored program from the cache,
            XLA executable compiled here), "compiled" (traced, lowered and compiled here) or "memory"
            (got earlier in this process).
        lower_s: seconds spent tracing and lowering (or loading the stored program).
        compile_s: seconds spent in XLA compilation (or loading its executable from the cache).
        tier: "full" (compiled with the options asked for) or "quick" (at LLVM level 0, until the
            background upgrade's executable replaces it: stagejax/_upgrade.py).
    """

    name: str
    source: str
    lower_s: float
    compile_s: float
    _executable: Callable
    _static_args: object
    _args_tree: object
    _out: tuple
    tier: str = "full"
    _full_exe: Path | None = None  # a quick program's upgrade, swapped in when it appears
    _sharing: tuple = ()  # per array leaf, its position among the distinct arrays (the program's inputs)

    def __call__(self, *args):
        dyn, _ = eqx.partition(args, eqx.is_array)
        leaves, tree = jax.tree.flatten(dyn)
        if tree != self._args_tree:
            raise ValueError(f"program {self.name!r} was compiled for other arguments: {tree}")
        distinct, aliases = distinct_arrays(leaves)
        if aliases.index != self._sharing:
            raise ValueError(
                f"program {self.name!r} was compiled for arguments that share their arrays differently; "
                "get it again with compile_program for these arguments."
            )
        out_leaves = self._executable(*distinct)
        out_tree, out_static = self._out
        return eqx.combine(jax.tree.unflatten(out_tree, out_leaves), out_static)

    def with_source(self, source: str) -> CompiledProgram:
        return dataclasses.replace(self, source=source, lower_s=0.0, compile_s=0.0)


def _read(path: Path):
    try:
        with open(path, "rb") as f:
            blob = pickle.load(f)
        os.utime(path)  # last use, for the pruning in _write
        skeleton, out_static = pickle.loads(blob["out"])
        return jax.export.deserialize(blob["exported"]), (jax.tree.structure(skeleton), out_static)
    except FileNotFoundError:
        return None
    except Exception as err:  # a truncated or foreign file: recompile and overwrite it
        _warn_once(f"read:{path.name}", f"ignoring the unreadable stored program {path} ({err}).")
        return None


def _store(path: Path, data: bytes) -> None:
    """Write `data` to `path` atomically, then keep the newest `_STORED_PROGRAMS` files of its kind."""
    tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
    with open(tmp, "wb") as f:
        f.write(data)
    os.replace(tmp, path)
    stored = sorted(path.parent.glob(f"*{path.suffix}"), key=lambda f: f.stat().st_mtime)
    for old in stored[:-_STORED_PROGRAMS]:
        old.unlink(missing_ok=True)


def _write(path: Path, exported, out) -> None:
    try:
        # The output's structure travels as a skeleton (the PyTree with placeholder leaves): a pickled
        # treedef need not unflatten in another process (equinox's sentinels are per process).
        out_tree, out_static = out
        skeleton = jax.tree.unflatten(out_tree, [0] * out_tree.num_leaves)
        blob = {"exported": exported.serialize(), "out": pickle.dumps((skeleton, out_static))}
        _store(path, pickle.dumps(blob))
    except Exception as err:  # full disk, unpicklable output: the program still runs, uncached
        _warn_once("write", f"could not store the program {path.name} ({err}); it is not cached.")


@contextlib.contextmanager
def recorded_programs(into: list):
    """Within the block, append (name, source, lower_s, compile_s, tier) of every program got to `into`."""
    _recorders.append(into)
    try:
        yield into
    finally:
        _recorders.remove(into)


def program_records(programs: list) -> list[dict]:
    """What `recorded_programs` collected, one record per program name (its first use), for reports.

    Returns:
        [{"name", "source", "seconds", "tier"}], seconds = tracing and lowering (or loading) plus
        compiling; tier "full" or "quick" (`CompiledProgram`).
    """
    seen: dict = {}
    for name, source, lower_s, compile_s, tier in programs:
        seen.setdefault(name, {"name": name, "source": source, "seconds": lower_s + compile_s, "tier": tier})
    return list(seen.values())


def _record(program: CompiledProgram) -> CompiledProgram:
    for into in _recorders:
        into.append(record_of(program))
    return program


def record_of(program: CompiledProgram) -> tuple:
    """(name, source, lower_s, compile_s, tier) of a program, as `recorded_programs` collects them."""
    return (program.name, program.source, program.lower_s, program.compile_s, program.tier)


def _upgraded(program: CompiledProgram) -> CompiledProgram:
    """A quick-tier program with its full-tier executable swapped in, once the upgrade has stored it."""
    if program._full_exe is None or not program._full_exe.exists():
        return program
    compiled = _read_executable(program._full_exe)
    if compiled is None:
        return program
    return dataclasses.replace(program, _executable=compiled, tier="full", _full_exe=None)


def compile_program(
    name: str,
    fn: Callable,
    *args,
    compiler_options: str | dict | None = "solve",
    store: bool = True,
    quick: bool = False,
    on_compile: Callable[[], None] | None = None,
    on_traced: Callable[[], None] | None = None,
) -> CompiledProgram:
    """Compile `fn(*args)` once per structure, through the stored programs and JAX's cache.

    Arrays in `args` (at any depth of their PyTrees) are the program's inputs; everything else is static,
    as with `eqx.filter_jit`.

    Arguments:
        name: a short name of what the program computes (part of the key and of the file name).
        fn: the function; its output must be a PyTree of arrays and static values.
        args: its arguments.
        compiler_options: XLA compiler options of this compile: a kind of stagejax's own ("solve", the
            default, or "sweep": `stagejax.nlp.compiler_options(kind)`), a dict, or None for XLA's defaults.
        store: keep the program in the stored programs (False: in memory and in JAX's cache only, e.g.
            for arguments sharded over several devices: a stored program is lowered for one device).
        quick: where no executable with `compiler_options` is stored yet, compile one at LLVM level 0
            (sooner, slower code) and have the full one compiled in the background (stagejax/_upgrade.py).
            For programs a process runs a few times (a single solve), not for a sweep's many cases.
        on_compile: called (in this thread) as soon as it is known that the program is not loaded from
            the stored programs: it is traced, and its XLA executable compiled or found in JAX's cache.
        on_traced: called (in this thread) once the work that holds Python's GIL for long is over: before
            the XLA compile of a traced program, or once a stored program is read.

    Returns:
        The CompiledProgram.
    """
    if isinstance(compiler_options, str):
        from .nlp._compile import compiler_options as options_of

        compiler_options = options_of(compiler_options)
    root = enable_cache()
    dyn, static = eqx.partition(args, eqx.is_array)
    leaves, args_tree = jax.tree.flatten(dyn)
    # The program's inputs are the distinct arrays, each once (stagejax/_shared_leaves.py); which leaves
    # share one is part of the key.
    leaves, sharing = distinct_arrays(leaves)
    key = fingerprint(name, fn, args, compiler_options, sharing=sharing.index)
    if key is not None and not store:
        key = "memory:" + key
    if key is not None and key in _memory:
        _memory.move_to_end(key)
        _memory[key] = _upgraded(_memory[key])
        return _record(_memory[key].with_source("memory"))
    # Host arrays to the device in one call: jnp.asarray would convert them one by one, each through an
    # eagerly compiled conversion the first time a shape is met.
    host = [i for i, leaf in enumerate(leaves) if not isinstance(leaf, jax.Array)]
    for i, leaf in zip(host, jax.device_put([np.asarray(leaves[i]) for i in host]), strict=True):
        leaves[i] = leaf

    t = time.perf_counter()
    path = None
    if root is not None and key is not None and store:
        path = root / "programs" / f"{name}-{key[:40]}.bin"
    stored = _read(path) if path is not None else None
    if stored is None:
        if on_compile is not None:
            on_compile()
        box = {}

        def flat(*distinct):
            a = eqx.combine(jax.tree.unflatten(args_tree, sharing.rebuild(distinct)), static)
            out_dyn, out_static = eqx.partition(fn(*a), eqx.is_array)
            out_leaves, out_tree = jax.tree.flatten(out_dyn)
            box["out"] = (out_tree, out_static)
            return out_leaves

        exported = None
        if path is not None:
            specs = [jax.ShapeDtypeStruct(leaf.shape, leaf.dtype) for leaf in leaves]
            try:
                exported = jax.export.export(jax.jit(flat))(*specs)
            except Exception:
                # Host callbacks (jax.debug.print, ESGRA(verbose=True)) cannot be serialised.
                path = None
        if exported is None:
            # Not stored: lowered as the arguments are (with their shardings, if any).
            lowered = jax.jit(flat).lower(*leaves)
        else:
            lowered = jax.jit(exported.call).lower(*leaves)
            _write(path, exported, box["out"])
        out = box["out"]
    else:
        exported, out = stored
        lowered = None
    lower_s = time.perf_counter() - t
    if stored is not None and on_traced is not None:
        on_traced()
    t = time.perf_counter()
    executables = path is not None and _state["executables"]
    full_path = _executable_path(path) if executables else None
    if executables:
        note_used(full_path)
    compiled = _read_executable(full_path) if stored is not None and executables else None
    tier = "full"
    quick = quick and executables and compiled is None and _upgrade.enabled()
    if quick:
        tier = "quick"
        if stored is not None:
            compiled = _read_executable(_executable_path(path, quick=True))
    hit = compiled is not None
    # The background worker (stagejax/_upgrade.py) compiles the full executable of a quick program, and
    # of one whose compile came from JAX's cache (below).
    background = quick
    if compiled is None:
        if lowered is None:
            if on_compile is not None:
                on_compile()
            lowered = jax.jit(exported.call).lower(*leaves)
        options = {**(compiler_options or {}), **_upgrade.QUICK_OPTIONS} if quick else compiler_options
        if stored is None and on_traced is not None:
            on_traced()
        compiled, hit = _xla_compile(lowered, options)
        # Only an executable compiled here is written: one JAX loaded from its cache serialises without
        # its kernels. Where JAX's cache had it (the same XLA program under a new key, e.g. after an
        # update of stagejax), the background worker compiles the executable to store; until then runs
        # lower the program and load it from JAX's cache.
        if executables and not hit:
            _write_executable(_executable_path(path, quick=quick), compiled, exported)
        elif executables and _upgrade.enabled():
            background = True
    if background:
        try:
            _upgrade.request(path, full_path, compiler_options, host_tag())
        except OSError as err:  # an unwritable request or log: the program runs as it is
            _warn_once("upgrade", f"could not ask for the full compile of {path.name} ({err}).")
    full_exe = full_path if quick else None
    compile_s = time.perf_counter() - t
    source = {(False, False): "compiled", (False, True): "traced", (True, False): "recompiled"}.get(
        (stored is not None, hit), "loaded"
    )
    program = CompiledProgram(
        name,
        source,
        lower_s,
        compile_s,
        compiled,
        static,
        args_tree,
        out,
        tier=tier,
        _full_exe=full_exe,
        _sharing=sharing.index,
    )
    if key is not None:
        _memory[key] = program
        while len(_memory) > _MEMORY_SIZE:
            _memory.popitem(last=False)
    return _record(program)


def submit_traced(pool, get: Callable, *args, **kwargs):
    """Run `get(*args, on_traced=..., **kwargs)` in the executor `pool` and return its future once the
    program is traced (or `get` has ended).

    `get` is `compile_program`, or a function that hands `on_traced` to it. A trace is Python holding the
    GIL, so work started beside it in this thread (the guess's own trace) would slow it down; work started
    after it overlaps the XLA compile, which runs without the GIL.
    """
    traced = threading.Event()
    future = pool.submit(get, *args, on_traced=traced.set, **kwargs)
    future.add_done_callback(lambda _: traced.set())
    traced.wait()
    return future


def memoized(name: str, fn: Callable, *args):
    """`fn(*args)` for a result decided by the arguments alone, kept in the cache directory (`memo/`).

    For the structure a run derives from a problem before compiling anything (index maps, sparsity
    patterns and colourings, shape checks): the key is the fingerprint of `fn` and `args`, array values
    included, so only the same problem finds the entry. The result must pickle. Without a cache, or
    with arguments the fingerprint cannot vouch for, `fn(*args)` is simply called.
    """
    root = enable_cache()
    key = fingerprint(name, fn, args, None, values=True) if root is not None else None
    if key is None:
        return fn(*args)
    if key in _memo:
        _memo.move_to_end(key)
        return _memo[key]
    path = root / "memo" / f"{name}-{key[:40]}.pkl"
    found = False
    try:
        with open(path, "rb") as f:
            (result,) = pickle.loads(zlib.decompress(f.read()))
        os.utime(path)
        found = True
    except FileNotFoundError:
        pass
    except Exception as err:  # a truncated or foreign file: computed again and overwritten
        _warn_once(f"read:{path.name}", f"ignoring the unreadable entry {path} ({err}).")
    if not found:
        # Outside the handlers above: an error of fn (bad input) is raised as itself, not as a
        # consequence of the missing entry.
        result = fn(*args)
        try:
            path.parent.mkdir(exist_ok=True)
            # Compressed: sparsity patterns are mostly zeros (VLM-1 at 20 segments: 2 MB raw).
            _store(path, zlib.compress(pickle.dumps((result,)), 1))
        except Exception as err:  # full disk, a result that does not pickle: computed every run
            _warn_once("write-memo", f"could not store {path.name} ({err}).")
    _memo[key] = result
    while len(_memo) > _MEMORY_SIZE:
        _memo.popitem(last=False)
    return result
