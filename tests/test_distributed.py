"""Sweeps over two processes on JAX's distributed runtime, started here on 127.0.0.1.

The two-process job must give the one-process table exactly (the same single-case program on the same
inputs), process 0 must write every batch (its own and the other's) once, a rerun must resume from the
written batches and solve nothing, and a process that cannot reach its coordinator must stop with a
message naming the address. A brachistochrone family (g varies) keeps the processes to small programs.
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

_JOB = textwrap.dedent(
    """
    import sys
    import numpy as np
    import stagejax.sweeps as sw

    coordinator, out, runner = sys.argv[1], sys.argv[4], sys.argv[5]
    processes, process = int(sys.argv[2]), int(sys.argv[3])
    sw.initialize_distributed(coordinator, processes, process, timeout_s=120)  # before any JAX work
    sw.initialize_distributed(coordinator, processes, process)  # a second call: already in the job

    import equinox as eqx
    import jax
    import stagejax as sj
    from stagejax.scenarios.textbook import brachistochrone as B

    tp0 = sj.transcribe(B.brachistochrone_problem(), sj.HermiteSimpson(segments=10))

    def build(v):
        return eqx.tree_at(lambda tp: tp.problem.phases[0].dynamics.g, tp0, v["g"])

    family = sw.FunctionFamily(build, (("g", B.G),))
    # 7 cases in batches of 2: 4 batches, the last one short; each process takes two.
    r = sw.sweep(family, {"g": np.linspace(9.0, 11.0, 7)}, batch=2, out=out, workers=1, runner=runner,
                 progress=False, figures=False)
    np.savez(f"{out}/result_{processes}_{process}.npz", z=r.z, status=r.status_codes,
             objective=r.table["objective"], cycles=r.table["cycles"], derivative=r.table["dobjective_dg"],
             computed=np.asarray(r.computed_batches, dtype=int), runner=r.runner,
             processes=jax.process_count(), nominal=r.nominal["objective"])
    """
)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _start(script, processes, process, out, port, runner):
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    return subprocess.Popen(
        [sys.executable, str(script), f"127.0.0.1:{port}", str(processes), str(process), str(out), runner],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def _job(script, processes, out, runner="auto"):
    port = _free_port()
    procs = [_start(script, processes, p, out, port, runner) for p in range(processes)]
    for p in procs:
        _, err = p.communicate(timeout=900)
        assert p.returncode == 0, err[-3000:]
    return [dict(np.load(out / f"result_{processes}_{p}.npz")) for p in range(processes)]


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    script = tmp_path_factory.mktemp("job") / "job.py"
    script.write_text(_JOB)
    one_dir, two_dir = tmp_path_factory.mktemp("one"), tmp_path_factory.mktemp("two")
    (one,) = _job(script, 1, one_dir)
    two = _job(script, 2, two_dir)
    log = (two_dir / "checkpoints").glob("*/computed.log")
    written = [int(line) for path in log for line in path.read_text().split()]
    again = _job(script, 2, two_dir)
    return one, two, again, written


def test_two_processes_give_the_one_process_table(runs):
    one, two, _, _ = runs
    assert one["processes"] == 1 and all(r["processes"] == 2 for r in two)
    # "auto" picks the threads on one CPU device per process, in both jobs.
    assert str(one["runner"]) == "threads" and all(str(r["runner"]) == "threads" for r in two)
    assert (one["status"] == 0).all(), one["status"]
    for r in two:  # every process ends with the whole table, bit for bit the one process's
        for name in ("z", "status", "objective", "cycles", "derivative", "nominal"):
            np.testing.assert_array_equal(r[name], one[name], err_msg=name)
    # The cases differ (t* ~ 1/sqrt(g)): a job that solved one case seven times would not pass.
    assert np.unique(one["objective"]).size == 7


def test_process_zero_writes_every_batch_once_and_a_rerun_resumes(runs):
    _, two, again, written = runs
    assert sorted(written) == [0, 1, 2, 3]  # process 1's batches (1 and 3) too, each once
    assert all(r["computed"].tolist() == [0, 1, 2, 3] for r in two)
    for r in again:  # the rerun solves nothing and returns the same table on both processes
        assert r["computed"].size == 0
        np.testing.assert_array_equal(r["z"], two[0]["z"])


def test_vmap_runner_shards_each_batch_over_both_processes(tmp_path):
    # The vmap runner: every batch is one vmapped solve sharded over the devices of both processes
    # (one each), gathered on both with gloo; the partitioned program agrees with one process's to
    # round-off (as the two-device sharding of tests/test_sweeps.py).
    script = tmp_path / "job.py"
    script.write_text(_JOB)
    (tmp_path / "two").mkdir()
    (one,) = _job(script, 1, tmp_path, "vmap")
    two = _job(script, 2, tmp_path / "two", "vmap")
    assert str(one["runner"]) == "vmap" and all(str(r["runner"]) == "vmap" for r in two)
    for r in two:
        np.testing.assert_array_equal(r["status"], one["status"])
        np.testing.assert_array_equal(r["cycles"], one["cycles"])
        np.testing.assert_allclose(r["objective"], one["objective"], rtol=1e-12)
        np.testing.assert_allclose(r["z"], one["z"], rtol=0, atol=1e-9)
    np.testing.assert_array_equal(two[0]["z"], two[1]["z"])  # the same gathered table on both


def test_unreachable_coordinator_is_named_within_the_timeout():
    from stagejax.sweeps import initialize_distributed

    port = _free_port()  # nothing listens there
    code = f"import stagejax.sweeps as sw\nsw.initialize_distributed('127.0.0.1:{port}', 2, 1, timeout_s=5)\n"
    started = time.perf_counter()
    done = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=300, env=dict(os.environ)
    )
    assert done.returncode != 0
    assert f"127.0.0.1:{port}" in done.stderr and "RuntimeError" in done.stderr, done.stderr[-2000:]
    assert time.perf_counter() - started < 120  # a timeout, not a hang
    with pytest.raises(ValueError, match="HOST:PORT"):
        initialize_distributed("localhost", 2, 0)
    with pytest.raises(ValueError, match="process_id"):
        initialize_distributed("127.0.0.1:1234", 2, 2)


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--num-processes", "2"], "needs --coordinator HOST:PORT"),
        (["--coordinator", "nohost", "--num-processes", "2"], "expected HOST:PORT"),
        (["--coordinator", "127.0.0.1:12355", "--num-processes", "2", "--process-id", "2"], "process_id=2"),
    ],
)
def test_command_line_refuses_a_bad_job(extra, message, capsys):
    from stagejax import cli

    code = cli.main(["sweep", "vlm1", "--grid", "r2=0.13", *extra])
    assert code == 2
    assert message in capsys.readouterr().err
