"""stagejax's cache of compiled programs (stagejax/_cache.py).

What is checked: the stored-program key sees every structural change and ignores array values (so one
program serves every data file of one structure); a fresh process loads every program of the main job and
gets bit-identical results; the cache turned off gives the same results; an unwritable directory or a
corrupt entry gives one warning and a correct run. The end-to-end checks run the command line in
subprocesses, each with its own cache directory, so that they do not depend on the suite's cache.
"""

import dataclasses
import json
import os
import pickle
import subprocess
import sys
import threading
import zlib
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers.brachistochrone import brachistochrone_problem

from stagejax import (
    ESGRA,
    LBFGS,
    BacktrackingStep,
    DenseGram,
    Flat,
    FletcherReeves,
    HermiteSimpson,
    MultipleShooting,
    _cache,
    transcribe,
)
from stagejax._solve import _run
from stagejax.scenarios.vehicle_data import load_vehicle_data
from stagejax.scenarios.vlm1 import vlm1_problem

# The command-line tests' mesh (tests/test_cli.py, tests/test_vlm1.py, the notebooks): small and shared.
SEGMENTS = 5


def _key(tp, solver=None, z0=None):
    z0 = jnp.zeros(tp.layout.size) if z0 is None else z0
    return _cache.fingerprint("solve", _run, (tp, z0, ESGRA() if solver is None else solver), None)


@pytest.fixture(scope="module")
def nominal():
    return transcribe(vlm1_problem("1"), HermiteSimpson(segments=SEGMENTS))


def test_key_ignores_array_values(nominal):
    # A data file that changes only numbers (the stage-2 Isp and structural ratio) keeps the key: the
    # numbers are inputs of the compiled program.
    data = load_vehicle_data()
    vehicle = dataclasses.replace(
        data.vehicle, isp=data.vehicle.isp.at[1].set(280.0), r=data.vehicle.r.at[1].set(0.12)
    )
    other = transcribe(vlm1_problem("1", data=dataclasses.replace(data, vehicle=vehicle)), nominal.method)
    assert not np.allclose(np.asarray(other.problem.phases[3].dynamics.vehicle.isp), data.vehicle.isp)
    assert _key(nominal) is not None
    assert _key(other) == _key(nominal)
    assert _key(nominal, z0=jnp.ones(nominal.layout.size)) == _key(nominal)


def test_key_sees_every_structural_change(nominal):
    keys = {
        "nominal": _key(nominal),
        "mesh": _key(transcribe(nominal.problem, HermiteSimpson(segments=SEGMENTS + 1))),
        "transcription": _key(transcribe(nominal.problem, MultipleShooting(segments=SEGMENTS))),
        "scenario": _key(transcribe(vlm1_problem("2"), nominal.method)),
        "laws": _key(transcribe(vlm1_problem("1", free_attitude=True), nominal.method)),
        "solver option": _key(nominal, ESGRA(eps_q=1e-9)),
        "solver direction": _key(nominal, ESGRA(direction=FletcherReeves())),
        "direction memory": _key(nominal, ESGRA(direction=LBFGS(memory=4))),
        "step rule": _key(nominal, ESGRA(step_rule=BacktrackingStep())),
        "gram solver": _key(nominal, ESGRA(gram=DenseGram())),
        "loop schedule": _key(nominal, ESGRA(loop=Flat())),
    }
    assert None not in keys.values()
    assert len(set(keys.values())) == len(keys), keys


SCALE = 2.0


def _scaled(x):
    return SCALE * x


def test_user_code_counts_by_its_code_closures_and_globals():
    global SCALE
    x = (jnp.zeros(3),)
    key = _cache.fingerprint("f", _scaled, x, None)
    assert key is not None and key == _cache.fingerprint("f", _scaled, x, None)
    SCALE = 3.0  # a module global the function names: a new program
    try:
        assert _cache.fingerprint("f", _scaled, x, None) != key
    finally:
        SCALE = 2.0

    def times(c):
        return lambda x: c * x

    closures = {_cache.fingerprint("g", times(c), x, None) for c in (1.0, 2.0)}
    assert len(closures) == 2
    codes = {_cache.fingerprint("h", f, x, None) for f in (lambda x: x + 1.0, lambda x: x - 1.0)}
    assert len(codes) == 2


class _Opaque:
    """An object the fingerprint knows nothing about (not a dataclass, not a function)."""

    def __call__(self, x):
        return 2.0 * x


@pytest.mark.parametrize(
    "method", [HermiteSimpson(segments=3), MultipleShooting(segments=3)], ids=["hs", "ms"]
)
def test_transcribed_functions_export_so_their_programs_can_be_stored(method):
    # A program is stored only if jax.export serialises it, which fails on host callbacks (an integration
    # with diffrax's throw=True is one): then nothing of it is cached, and every run compiles it again.
    tp = transcribe(brachistochrone_problem(), method)
    z = jax.ShapeDtypeStruct(tp.guess().shape, jnp.float64)
    for fn in (tp.nlp.objective, tp.nlp.eq, tp.nlp.eq_jac):
        assert jax.export.export(jax.jit(lambda z, fn=fn: fn(z)))(z).serialize()


def test_unknown_objects_are_compiled_but_not_stored():
    assert _cache.fingerprint("f", _Opaque(), (jnp.zeros(3),), None) is None
    program = _cache.compile_program("opaque", _Opaque(), np.arange(3.0))
    assert program.source in ("compiled", "traced")
    np.testing.assert_array_equal(np.asarray(program(np.arange(3.0))), [0.0, 2.0, 4.0])


def _weighted(pair, c):
    a, b = pair
    return a * c + b


def test_a_program_takes_each_shared_array_once_and_refuses_other_sharing():
    # Arguments that hold one array twice give a program with that array as one input
    # (stagejax/_shared_leaves.py); which leaves are shared is part of its key, so the same structure
    # with two distinct arrays gets a program of its own, and a program is never called with a sharing
    # it was not compiled for (it would read one array for both).
    a = np.arange(3.0)
    shared = _cache.compile_program("shared", _weighted, (a, a), 2.0)
    separate = _cache.compile_program("shared", _weighted, (a, a + 1.0), 2.0)
    assert _cache.fingerprint("f", _weighted, ((a, a), 2.0), None, sharing=(0, 0, 1)) != _cache.fingerprint(
        "f", _weighted, ((a, a), 2.0), None, sharing=(0, 1, 2)
    )
    np.testing.assert_array_equal(np.asarray(shared((a, a), 2.0)), 3.0 * a)
    np.testing.assert_array_equal(np.asarray(separate((a, a + 1.0), 2.0)), 3.0 * a + 1.0)
    with pytest.raises(ValueError, match="share their arrays differently"):
        shared((a, a + 1.0), 2.0)


def _cli(cache: str, tmp_path: Path, tag: str) -> dict:
    env = {**os.environ, "STAGEJAX_CACHE_DIR": cache}
    out = tmp_path / tag
    argv = [sys.executable, "-m", "stagejax", "solve", "vlm1", "--segments", str(SEGMENTS)]
    proc = subprocess.run(
        [*argv, "--out", str(out)], env=env, capture_output=True, text=True, timeout=900, check=False
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    record = json.loads((out / "vlm1_1_collocation.json").read_text())
    record["stderr"] = proc.stderr
    return record


@pytest.mark.slow
def test_fresh_process_loads_every_program_with_identical_results(tmp_path):
    cache = str(tmp_path / "cache")
    cold = _cli(cache, tmp_path, "cold")
    warm = _cli(cache, tmp_path, "warm")
    assert {p["source"] for p in cold["programs"]} <= {"compiled", "traced"}
    # The cold run also compiled the decision vector's unpacking, to compile the summary's programs on
    # the guess while the solve's program compiled; the warm run loads the solve's program and has no use
    # for it.
    assert {p["name"] for p in cold["programs"]} - {p["name"] for p in warm["programs"]} == {"unpack"}
    assert {p["source"] for p in warm["programs"]} == {"loaded"}
    assert {"simulate", "solve"} <= {p["name"] for p in warm["programs"]}
    # The command remembers the executables it read, for the next run of the same command to preload.
    (index,) = (Path(cache) / "invocations").glob("solve-*.json")
    remembered = json.loads(index.read_text())
    assert any(Path(p).name.startswith("solve-") for p in remembered)
    assert all(Path(p).suffix == ".exe" and Path(p).exists() for p in remembered)
    # The same program on the same machine: bit-identical, not merely close.
    assert warm["payload_kg"] == cold["payload_kg"]
    assert warm["cycles"] == cold["cycles"]
    assert warm["resim_final"] == cold["resim_final"]
    assert warm["history"] == cold["history"]
    # The cache turned off compiles in the process, as the cold run did, and gives the numbers of a program
    # loaded from the cache: shown on the problem's derived-numbers program (one of the cold run's).
    off = _child("off", _PROBLEM)
    loaded = _child(cache, _PROBLEM)
    assert off.returncode == 0 and loaded.returncode == 0, off.stderr + loaded.stderr
    assert off.stdout == loaded.stdout
    assert not list(Path("off").glob("*"))  # STAGEJAX_CACHE_DIR=off is not a directory name
    assert "stagejax cache" not in cold["stderr"] + warm["stderr"] + off.stderr + loaded.stderr


def _child(cache: str, code: str, **extra_env: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "STAGEJAX_CACHE_DIR": cache, **extra_env}
    return subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=600, check=False
    )


# Builds the VLM-1 problem (its derived numbers are a compiled program) and prints its state scale.
_PROBLEM = (
    "import numpy as np; from stagejax.scenarios.vlm1 import vlm1_problem; "
    "print(repr(np.asarray(vlm1_problem('1').state_scale).tolist()))"
)


def test_unwritable_cache_dir_warns_once_and_runs(tmp_path):
    blocker = tmp_path / "a_file"
    blocker.write_text("not a folder")
    bad = _child(str(blocker / "cache"), _PROBLEM)
    good = _child("off", _PROBLEM)
    assert bad.returncode == 0, bad.stderr
    assert bad.stderr.count("stagejax cache:") == 1
    assert "not writable" in bad.stderr and "running without the cache" in bad.stderr
    assert bad.stdout == good.stdout


def test_corrupt_entries_are_recompiled(tmp_path):
    cache = tmp_path / "cache"
    first = _child(str(cache), _PROBLEM)
    assert first.returncode == 0, first.stderr
    assert list((cache / "programs").glob("ascent_numbers-*.exe"))
    stored = list((cache / "programs").glob("ascent_numbers-*.bin"))
    executables = list((cache / "xla").glob("*-cache"))
    assert stored and executables
    for path in stored + executables:
        path.write_bytes(b"garbage")
    second = _child(str(cache), _PROBLEM)
    assert second.returncode == 0, second.stderr
    assert "ignoring the unreadable stored program" in second.stderr
    assert second.stdout == first.stdout
    # The corrupt stored program was replaced by a good one: a third run reads it without a warning.
    third = _child(str(cache), _PROBLEM)
    assert "unreadable" not in third.stderr and third.stdout == first.stdout
    # A corrupt stored executable alone: the stored program is lowered and compiled again.
    (exe,) = (cache / "programs").glob("ascent_numbers-*.exe")
    exe.write_bytes(b"garbage")
    fourth = _child(str(cache), _PROBLEM)
    assert fourth.returncode == 0, fourth.stderr
    assert fourth.stderr.count("ignoring the unreadable stored executable") == 1
    assert fourth.stdout == first.stdout


def test_an_executable_for_one_device_is_not_run_on_two(tmp_path):
    # A process with two (forced host) devices, as in a sharded sweep, finds the programs that a process
    # with one device stored: it must compile its own executable, not load one made for one device.
    cache = tmp_path / "cache"
    one = _child(str(cache), _PROBLEM)
    assert one.returncode == 0, one.stderr
    two = _child(str(cache), _PROBLEM, XLA_FLAGS="--xla_force_host_platform_device_count=2")
    assert two.returncode == 0, two.stderr[-3000:]
    assert two.stdout == one.stdout
    assert len(list((cache / "programs").glob("ascent_numbers-*.exe"))) == 2


def test_a_cache_hit_in_another_thread_is_not_counted_as_this_compiles():
    # The command compiles the solve's program in one thread while another gets the guess's programs; a hit
    # in JAX's cache over there must not label the solve "traced" (and so leave its executable unstored).
    from stagejax._executables import _XlaHits

    hits = _XlaHits()
    jax.monitoring.register_event_listener(hits)
    try:
        hit = "/jax/compilation_cache/cache_hits"
        other = threading.Thread(target=jax.monitoring.record_event, args=(hit,))
        other.start()
        other.join()
        assert hits.hits == 0
        jax.monitoring.record_event("/jax/compilation_cache/cache_misses")
        assert hits.hits == 0
        jax.monitoring.record_event(hit)
        assert hits.hits == 1
    finally:
        jax.monitoring.unregister_event_listener(hits)


def _doubled(x):
    return 2.0 * np.asarray(x)


def _refused(x):
    raise ValueError("bad input")


def test_memoized_results_come_from_memory_then_disk_and_errors_are_raised_as_themselves():
    x = np.arange(3.0)
    key = _cache.fingerprint("doubled", _doubled, (x,), None, values=True)
    path = _cache.enable_cache() / "memo" / f"doubled-{key[:40]}.pkl"
    # The value an earlier run of this test planted in the suite's cache (below) goes first.
    path.unlink(missing_ok=True)
    _cache._memo.clear()
    first = _cache.memoized("doubled", _doubled, x)
    np.testing.assert_array_equal(first, [0.0, 2.0, 4.0])
    assert _cache.memoized("doubled", _doubled, x) is first  # this process: the same object
    assert path.exists()
    # Another process finds the entry on disk: a planted value proves it is read, not recomputed.
    path.write_bytes(zlib.compress(pickle.dumps(("from disk",))))
    _cache._memo.clear()
    assert _cache.memoized("doubled", _doubled, x) == "from disk"
    # Array values are part of the key.
    np.testing.assert_array_equal(_cache.memoized("doubled", _doubled, x + 1.0), [2.0, 4.0, 6.0])
    with pytest.raises(ValueError, match="bad input") as info:
        _cache.memoized("refused", _refused, x)
    assert info.value.__context__ is None


# A program asked for with quick=True (the quick tier, stagejax/_upgrade.py): its source, tier and values,
# and with an argument, the same again after the background upgrade is done (in memory: swapped in).
_QUICK = """
import json, sys
import jax, jax.numpy as jnp, numpy as np
jax.config.update("jax_enable_x64", True)
from stagejax import _cache, _upgrade
def f(x):
    return jnp.cumsum(jnp.sin(x) * x) / (1.0 + x @ x)
x = np.linspace(0.0, 1.0, 7)
def get():
    p = _cache.compile_program("quick_toy", f, x, quick=True)
    return [p.source, p.tier, np.asarray(p(x)).tolist()]
out = [get()]
if len(sys.argv) > 1:
    out.append(_upgrade.wait(_cache.cache_dir(), 300))
    out.append(get())
print(json.dumps(out))
"""


def _flags_without_level() -> str:
    # The suite's XLA_FLAGS choose LLVM level 0, which turns the quick tier and the background worker off:
    # the children that use them run without.
    return " ".join(f for f in os.environ.get("XLA_FLAGS", "").split() if "optimization_level" not in f)


def _quick_child(cache: str, *argv: str, **extra_env: str) -> list:
    env = {**os.environ, "STAGEJAX_CACHE_DIR": cache, "XLA_FLAGS": _flags_without_level(), **extra_env}
    proc = subprocess.run(
        [sys.executable, "-c", _QUICK, *argv],
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
        check=False,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "stagejax cache" not in proc.stderr, proc.stderr
    return json.loads(proc.stdout.strip().splitlines()[-1])


def test_quick_tier_answers_first_and_the_upgrade_replaces_it(tmp_path):
    from stagejax import _upgrade

    cache = tmp_path / "cache"
    first, done, swapped = _quick_child(str(cache), "wait")
    assert first[:2] == ["compiled", "quick"]
    assert done is True
    # The same process, after the background worker stored the full executable: swapped in at its next use.
    assert swapped[:2] == ["memory", "full"]
    # A fresh process loads the full executable.
    (loaded,) = _quick_child(str(cache))
    assert loaded[:2] == ["loaded", "full"]
    # Code from another LLVM level: the same numbers to round-off.
    np.testing.assert_allclose(swapped[2], first[2], rtol=1e-14, atol=0)
    np.testing.assert_array_equal(loaded[2], swapped[2])
    files = {f.name for f in (cache / "programs").iterdir()}
    assert not any(name.endswith(("-quick.exe", ".upgrade", ".upgrade-failed")) for name in files), files
    assert _upgrade.LOCK not in files
    assert "upgraded quick_toy-" in (cache / "programs" / ".upgrader.log").read_text()
    # Turned off, or with an optimisation level set in XLA_FLAGS (as the suite does): compiled in full.
    (off,) = _quick_child(str(tmp_path / "off"), STAGEJAX_QUICK_COMPILE="off")
    (level,) = _quick_child(str(tmp_path / "level"), XLA_FLAGS="--xla_backend_optimization_level=1")
    assert off[:2] == level[:2] == ["compiled", "full"]
    assert not list((tmp_path / "off" / "programs").glob("*.upgrade"))


# A program compiled in full (no quick tier), its stored files deleted but JAX's cache kept, compiled again:
# JAX's cache has its XLA program, so it is not compiled here and its executable cannot be stored from this
# process; the background worker compiles one. Prints the sources and whether the executable exists after.
_FROM_XLA_CACHE = """
import json
import jax, jax.numpy as jnp, numpy as np
jax.config.update("jax_enable_x64", True)
from stagejax import _cache, _upgrade
def f(x):
    return jnp.cumsum(jnp.cos(x) * x)
x = np.linspace(0.0, 1.0, 5)
first = _cache.compile_program("xla_hit_toy", f, x)
programs = _cache.cache_dir() / "programs"
for path in programs.glob("xla_hit_toy-*"):
    path.unlink()
_cache._memory.clear()
again = _cache.compile_program("xla_hit_toy", f, x)
waited = _upgrade.wait(_cache.cache_dir(), 300)
print(json.dumps([first.source, again.source, waited, len(list(programs.glob("xla_hit_toy-*.exe")))]))
"""


def test_a_program_from_jaxs_cache_gets_its_executable_in_the_background(tmp_path):
    proc = _child(str(tmp_path / "cache"), _FROM_XLA_CACHE, XLA_FLAGS=_flags_without_level())
    assert proc.returncode == 0, proc.stderr[-3000:]
    first, again, waited, executables = json.loads(proc.stdout.strip().splitlines()[-1])
    # "traced": traced here, its executable from JAX's cache.
    assert (first, again, waited, executables) == ("compiled", "traced", True, 1)
    assert "stagejax cache" not in proc.stderr, proc.stderr


# A program stored with its executable; then, as a later run of the same command does, the executable is
# preloaded from the remembered list (with a path that no longer exists) and taken by the program that
# names it. Prints what the test checks.
_PRELOAD = """
import json, os
from pathlib import Path
import jax, jax.numpy as jnp, numpy as np
jax.config.update("jax_enable_x64", True)
from stagejax import _cache, _executables
def f(x):
    return 3.0 * x
x = np.arange(3.0)
first = _cache.compile_program("preload_toy", f, x)
index = Path(os.environ["PRELOAD_INDEX"])
_executables.remember(index)
listed = _executables.remembered(index)
_cache._memory.clear()
_executables.preload([*listed, str(index.parent / "gone.exe")])
queued = sorted(Path(p).name for p in _executables._preloads)
again = _cache.compile_program("preload_toy", f, x)
print(json.dumps([first.source, [Path(p).name for p in listed], queued, again.source,
                  len(_executables._preloads), np.asarray(again(x)).tolist()]))
"""


def test_preloaded_executables_are_the_ones_read_and_stale_lists_are_harmless(tmp_path):
    from stagejax import _executables

    proc = _child(str(tmp_path / "cache"), _PRELOAD, PRELOAD_INDEX=str(tmp_path / "index.json"))
    assert proc.returncode == 0, proc.stderr[-3000:]
    first, listed, queued, again, left, values = json.loads(proc.stdout.strip().splitlines()[-1])
    assert first == "compiled" and again == "loaded"
    (exe,) = listed
    assert exe.startswith("preload_toy-") and exe.endswith(".exe")
    assert queued == [exe] and left == 0  # the missing path was skipped; the preloaded one was taken
    assert values == [0.0, 3.0, 6.0]
    # An unreadable or foreign index is no list.
    (tmp_path / "bad.json").write_text("{not json")
    (tmp_path / "dict.json").write_text('{"a": 1}')
    assert _executables.remembered(tmp_path / "bad.json") == []
    assert _executables.remembered(tmp_path / "dict.json") == []
    assert _executables.remembered(tmp_path / "missing.json") == []
