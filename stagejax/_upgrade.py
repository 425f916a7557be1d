"""Quick compiles now, full compiles in the background: the two tiers of a stored program's executable.

XLA's CPU compile of an ESGRA solve is mostly LLVM's work, and at LLVM optimisation level 0 it takes
40-50 % less time, for code that runs a few times slower (benchmarks/results/2026-12-24-quick-tier.md).
For a program met for the first time, the answer comes sooner from the quick code: `compile_program(...,
quick=True)` compiles it at level 0 (the quick tier), stores that executable beside the stored program,
and asks for an upgrade. One background process per cache directory (`main` below, at the lowest CPU
priority) compiles each requested program with the options the caller asked for (the full tier) and
stores that executable; later runs load it, and a process that still holds the quick one swaps it in at
its next `compile_program` of the program (stagejax/_cache.py).

The files, in the cache's `programs/`:
- `NAME-KEY.upgrade`: a request (JSON: the stored program, the executable to write, the options, the
  host tag the executable is for); the worker deletes it when done.
- `.upgrader`: the lock, holding the worker's process id while one runs.
- `NAME-KEY-HOST.upgrade-failed`: the error of a request that failed; that program is not requested again
  (it keeps its quick executable) until the file is deleted.
- `.upgrader.log`: the worker's output.

The quick tier is used on the CPU only, with a cache directory whose executables are stored, and not where
`XLA_FLAGS` chooses an optimisation level itself (the test suite does: it compiles everything at level 0).
`STAGEJAX_QUICK_COMPILE=off` turns it off: every program is compiled at once with the full options.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

ENV = "STAGEJAX_QUICK_COMPILE"
# What the quick tier adds to the caller's compiler options.
QUICK_OPTIONS = {"xla_backend_optimization_level": 0}
LOCK = ".upgrader"
# A lock this old whose process cannot be found is stale (its worker died without removing it).
_STALE_S = 60.0


def enabled() -> bool:
    """Whether a program asked for with quick=True gets the quick tier in this process."""
    import jax

    if os.environ.get(ENV, "").lower() == "off" or jax.default_backend() != "cpu":
        return False
    return "xla_backend_optimization_level" not in os.environ.get("XLA_FLAGS", "")


def failed_path(exe: Path) -> Path:
    return exe.with_suffix(".upgrade-failed")


def request(program: Path, exe: Path, options: dict | None, tag: str) -> None:
    """Ask for the full-tier executable `exe` of the stored `program`, and start the worker if none runs."""
    folder = program.parent
    if exe.exists() or failed_path(exe).exists():
        return
    blob = {"program": str(program), "exe": str(exe), "options": options or {}, "tag": tag}
    target = program.with_suffix(".upgrade")
    tmp = target.with_name(f"{target.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(blob))
    os.replace(tmp, target)
    _start_worker(folder)


def _holder_alive(lock: Path) -> bool:
    try:
        text = lock.read_text().strip()
        age = time.time() - lock.stat().st_mtime
    except OSError:
        return False
    if not text:  # being written by the process that just took it
        return age < _STALE_S
    try:
        os.kill(int(text), 0)
    except (ValueError, ProcessLookupError):
        return False
    except PermissionError:  # another user's process of that id: alive
        return True
    return True


def _take(lock: Path) -> bool:
    try:
        os.close(os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY))
        return True
    except FileExistsError:
        return False


def _start_worker(folder: Path) -> None:
    if not sys.executable:  # an embedded interpreter: no Python to start; the quick code stays in use
        return
    lock = folder / LOCK
    if not _take(lock):
        if _holder_alive(lock):
            return  # the running worker picks the request up
        lock.unlink(missing_ok=True)
        if not _take(lock):
            return
    with open(folder / ".upgrader.log", "ab") as log:
        proc = subprocess.Popen(
            [sys.executable, "-c", "from stagejax._upgrade import main; main()", str(folder.parent)],
            stdin=subprocess.DEVNULL,
            stdout=log,
            stderr=log,
            start_new_session=True,  # not stopped by the terminal's Ctrl-C to the command
            env={**os.environ, "STAGEJAX_CACHE_DIR": str(folder.parent)},
        )
    lock.write_text(str(proc.pid))


def pending(root: Path) -> list[Path]:
    """The upgrade requests not yet done in the cache directory `root`."""
    return sorted((Path(root) / "programs").glob("*.upgrade"))


def wait(root: Path, timeout: float = 900.0) -> bool:
    """Wait until the cache directory `root` has no pending request and no worker; False on timeout."""
    folder = Path(root) / "programs"
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if not pending(root) and not (folder / LOCK).exists():
            return True
        time.sleep(0.2)
    return False


def _work(root: Path) -> None:
    """The worker: upgrade every request, then give the lock back (and take it again for late requests)."""
    from . import _cache, _executables

    _cache.enable_cache()
    folder = root / "programs"
    lock = folder / LOCK
    while True:
        for req in pending(root):
            try:
                blob = json.loads(req.read_text())
            except (OSError, ValueError):
                req.unlink(missing_ok=True)
                continue
            exe = Path(blob["exe"])
            t = time.perf_counter()
            try:
                if blob["tag"] != _executables.host_tag():
                    raise RuntimeError("this process's devices differ from the requesting process's")
                _executables.upgrade_program(Path(blob["program"]), exe, blob["options"] or None)
                print(f"upgraded {exe.name} in {time.perf_counter() - t:.1f} s", flush=True)
            except Exception as err:
                failed_path(exe).write_text(f"{type(err).__name__}: {err}\n")
                print(f"could not upgrade {exe.name}: {err}", flush=True)
            req.unlink(missing_ok=True)
        lock.unlink(missing_ok=True)
        # A request written while the lock was going away would find the lock held and wait for nobody.
        if not pending(root) or not _take(lock):
            return
        lock.write_text(str(os.getpid()))


def main() -> None:
    """The worker process's entry point: `python -c "from stagejax._upgrade import main; main()" DIR`."""
    try:
        os.nice(19)  # the lowest priority: it yields the cores to whatever the user runs
    except OSError:
        pass
    import jax

    jax.config.update("jax_enable_x64", True)
    # Every upgrade is compiled here: an executable JAX loaded from its own cache would be stored
    # without its kernels (stagejax/_cache.py).
    jax.config.update("jax_enable_compilation_cache", False)
    _work(Path(sys.argv[1]))
