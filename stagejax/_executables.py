"""The XLA executables beside stagejax's stored programs (`programs/*.exe`, see stagejax/_cache.py).

An executable is for one backend, device kind, device count and host CPU (`host_tag`), is written only
when it was compiled in this process (one JAX loaded from its own cache serialises without its kernels),
and is loaded directly, without lowering its program again, when the LAPACK kernels it calls are ready.
A quick-tier executable (stagejax/_upgrade.py) carries `-quick` in its name.

Loading a large executable takes a good part of a second, without holding Python's GIL. A caller that
knows which executables a run will read (the command line remembers them per invocation, `remember` and
`preload`) has them loaded in a background thread while it builds its problem; `_read_executable` then
takes the loaded one. The executable read is still the one the program's key names, so a stale list costs
only the background work, never a wrong program.
"""

from __future__ import annotations

import concurrent.futures
import functools
import hashlib
import json
import os
import pickle
import re
import threading
from pathlib import Path

import jax

# stagejax/_cache.py imports this module at its top, so this one imports _cache inside the functions
# that use it.


class _XlaHits:
    """Counts JAX's persistent-cache hits of a compile while it runs (JAX reports them as monitoring events,
    in the thread that compiles: a compile in another thread at the same time is not counted)."""

    def __init__(self):
        self.hits = 0
        self._thread = threading.get_ident()

    def __call__(self, event: str, **_):
        if event == "/jax/compilation_cache/cache_hits" and threading.get_ident() == self._thread:
            self.hits += 1


def _xla_compile(lowered, options):
    counter = _XlaHits()
    jax.monitoring.register_event_listener(counter)
    try:
        try:
            compiled = lowered.compile(compiler_options=options)
        except Exception as err:  # an option this jaxlib does not know: XLA's defaults
            if options and "compiler_options" in str(err):
                compiled = lowered.compile()
            else:
                raise
    finally:
        jax.monitoring.unregister_event_listener(counter)
    return compiled, counter.hits > 0


@functools.cache
def host_tag() -> str:
    """The backend, device kind, local device count, platform version and (on the CPU) host processor an
    executable is for, and the id of the process's first device, which a serialised executable names: in a
    jax.distributed job process 0's is the single process's, each other process has its own. (An executable
    loaded in a process with another number of devices fails when it runs.)"""
    device = jax.local_devices()[0]
    parts = [jax.default_backend(), device.device_kind, str(getattr(device.client, "platform_version", ""))]
    parts.append(f"devices {jax.local_device_count()}, first {device.id}")
    if jax.default_backend() == "cpu":
        try:
            lines = Path("/proc/cpuinfo").read_text().splitlines()
        except OSError:
            lines = []
        parts += sorted({line for line in lines if line.startswith(("model name", "flags"))})
    return hashlib.sha256("\n".join(parts).encode()).hexdigest()[:16]


def _executable_path(path: Path, quick: bool = False) -> Path:
    return path.with_name(f"{path.stem}-{host_tag()}{'-quick' if quick else ''}.exe")


def _custom_calls(exported) -> set[str] | None:
    """The custom-call targets of a stored program (None where its text cannot be read)."""
    try:
        return set(re.findall(r"custom_call @([A-Za-z0-9_]+)", exported.mlir_module()))
    except Exception:
        return None


def _kernels_ready(targets: set[str]) -> bool:
    """Whether an executable calling `targets` may run without being lowered in this process.

    Lowering a LAPACK call (Cholesky, triangular solves) is what initialises jaxlib's LAPACK kernels on
    the CPU; an executable loaded without lowering would call them uninitialised. Only LAPACK targets are
    known here: an executable with any other custom call (or on a jax without this initialisation) is
    not loaded directly but goes through the lowering and JAX's cache.
    """
    if not targets:
        return True
    if jax.default_backend() != "cpu" or not all(t.startswith("lapack_") for t in targets):
        return False
    try:
        from jax._src.lax import linalg

        linalg.initialize_lapack()
    except Exception:
        return False
    return True


_preloads: dict[str, concurrent.futures.Future] = {}
_preload_lock = threading.Lock()
_used: list[str] = []


def preload(paths) -> None:
    """Start loading the executables `paths` (those that exist) in two background threads: the largest
    (the one a run waits for longest) in one, the rest from the smallest in the other. A path asked for
    before its turn is loaded by the asker instead."""
    paths = [Path(p) for p in paths]
    sizes = {}
    for p in paths:
        try:
            sizes[p] = p.stat().st_size
        except OSError:
            continue
    if not sizes:
        return
    order = sorted(sizes, key=sizes.get)
    with _preload_lock:
        for group in (order[-1:], order[:-1]):
            pool = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="stagejax-preload")
            for p in group:
                if str(p) not in _preloads:
                    _preloads[str(p)] = pool.submit(_load_executable, p)
            pool.shutdown(wait=False)


def note_used(path: Path) -> None:
    """Note that this process's programs read or will read the full-tier executable `path` (for
    `remember`), whether it exists yet or is compiled here or in the background."""
    _used.append(str(path))


def remember(index: Path) -> None:
    """Write the list of the executables this process's programs use (`note_used`) to `index` (JSON),
    for `preload` by a later run of the same invocation. Errors are ignored: the list is only a hint."""
    try:
        index.parent.mkdir(parents=True, exist_ok=True)
        tmp = index.with_name(f"{index.name}.{os.getpid()}.tmp")
        tmp.write_text(json.dumps(list(dict.fromkeys(_used))))
        os.replace(tmp, index)
    except OSError:
        pass


def remembered(index: Path) -> list[str]:
    """The executables a previous run of this invocation used (`remember`); [] if none or unreadable."""
    try:
        paths = json.loads(index.read_text())
    except (OSError, ValueError):
        return []
    return [p for p in paths if isinstance(p, str)] if isinstance(paths, list) else []


def _read_executable(path: Path):
    with _preload_lock:
        future = _preloads.pop(str(path), None)
    if future is not None and not future.cancel():
        return future.result()
    return _load_executable(path)


def _load_executable(path: Path):
    from jax.experimental import serialize_executable

    from . import _cache

    try:
        with open(path, "rb") as f:
            payload, in_tree, out_tree, targets = pickle.load(f)
        if not _kernels_ready(targets):
            return None
        os.utime(path)
        # On this process's first device: by default it would go to every device of the job.
        device = jax.local_devices()[0]
        return serialize_executable.deserialize_and_load(
            payload, in_tree, out_tree, backend=device.client, execution_devices=[device]
        )
    except FileNotFoundError:
        return None
    except Exception as err:  # truncated, foreign or for another jaxlib: compile again and overwrite it
        _cache._warn_once(f"read:{path.name}", f"ignoring the unreadable stored executable {path} ({err}).")
        return None


def _write_executable(path: Path, compiled, exported) -> None:
    from jax.experimental import serialize_executable

    from . import _cache

    targets = _custom_calls(exported)
    if targets is None or not _kernels_ready(targets):
        return
    try:
        _cache._store(path, pickle.dumps((*serialize_executable.serialize(compiled), targets)))
    except Exception as err:  # full disk, a backend that cannot serialise: JAX's cache still has it
        _cache._warn_once("write-exe", f"could not store the executable {path.name} ({err}).")


def upgrade_program(path: Path, exe: Path, options: dict | None) -> None:
    """Compile the stored program `path` with `options` and store its executable as `exe` (the upgrade
    worker's job, stagejax/_upgrade.py); its quick-tier executable is deleted."""
    from . import _cache

    if _cache.enable_cache() is None:
        raise RuntimeError("no cache directory")
    stored = _cache._read(path)
    if stored is None:
        raise RuntimeError(f"no stored program {path.name}")
    exported, _ = stored
    specs = [jax.ShapeDtypeStruct(a.shape, a.dtype) for a in exported.in_avals]
    compiled, hit = _xla_compile(jax.jit(exported.call).lower(*specs), options)
    if hit:  # from JAX's cache: it would be stored without its kernels
        raise RuntimeError("the compile came from JAX's cache; the worker must run with it off")
    _write_executable(exe, compiled, exported)
    if not exe.exists():
        raise RuntimeError("the executable could not be stored")
    _executable_path(path, quick=True).unlink(missing_ok=True)
