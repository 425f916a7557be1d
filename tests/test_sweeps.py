"""Tests of stagejax.sweeps and the VLM-1 family: the sweep table, resume, vmap vs loop, sensitivities vs
finite differences, sharding over two (forced host) devices, the optax design loop against a sweep, the
CLI parsing, and a sweep of a problem that is not VLM-1 against its analytic optimum.

The VLM-1 solves use scenario 2 (k1, k2 free with mp1 + mp2 fixed: a full staging optimization) on a
5-segment Hermite-Simpson mesh in batches of 4, so that one compile of the single-case function and one of
the batched function serve the VLM-1 tests of this file, and the scenario-2 sweep of
notebooks/02_technology_sweeps.ipynb as tests/test_notebooks.py runs it (its threads runner loads the
single-case program from the suite's cache; tests/conftest.py runs this file before that one on the same
worker). On that coarse mesh
the payload (206.34 kg nominal) is not the converged-mesh value, but every check here is a consistency
check of the sweep machinery on the same discretised problem. The sharding and the generic sweep use
brachistochrone families (small programs).
"""

from __future__ import annotations

import argparse
import csv
import os
import subprocess
import sys
import textwrap
import types

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import stagejax as sj
from stagejax import _cache
from stagejax._sweep_cli import add_sweep_subparser, parse_axis, rates
from stagejax.nlp import Status
from stagejax.physics.vehicle import Vehicle
from stagejax.scenarios._vehicle_values import (
    VehicleValues,
    find_vehicle,
    nominal_value,
    parse_name,
    set_vehicle_values,
    values_for,
)
from stagejax.scenarios.textbook import brachistochrone as B
from stagejax.scenarios.vlm1 import vlm1_solver
from stagejax.scenarios.vlm1_design import optimize_propellant_scale, sweep_optimum
from stagejax.scenarios.vlm1_sweep import VLM1Family, payload_sensitivities, sweep_vlm1, vlm1_family
from stagejax.sweeps import compile_case, full_factorial
from stagejax.sweeps._sweep import sweep_key

SCENARIO = "2"
SEGMENTS = 5
BATCH = 4
# 3 x 2 = 6 cases in two batches of 4 (the second one padded): the nominal point (r2 = 0.136,
# ms02 = 383 kg) is on the grid.
GRID = {"r2": [0.126, 0.136, 0.146], "ms02": [383.0, 433.0]}
MESSAGES = set(Status._index_to_message)
# The optax design loop against a sweep of the same variable (payload per kg of stage-1+2 propellant).
DESIGN_SCALES = (0.8, 0.9, 1.0, 1.1, 1.2)
DESIGN_STEPS = 12


@pytest.fixture(scope="module")
def swept(tmp_path_factory):
    out = tmp_path_factory.mktemp("sweep")
    # The vmapped runner: the one whose batch program these tests check (the default on this CPU is the
    # threads runner, test_threads_runner_gives_the_vmapped_table).
    result = sweep_vlm1(
        SCENARIO, GRID, segments=SEGMENTS, batch=BATCH, out=out, progress=False, runner="vmap"
    )
    return out, result


@pytest.fixture(scope="module")
def family():
    return vlm1_family(SCENARIO, "collocation", SEGMENTS)


@pytest.fixture(scope="module")
def tp(family):
    return family.base()


def _nominal_index(result):
    hits = np.flatnonzero(np.isclose(result.values[:, 0], 0.136) & np.isclose(result.values[:, 1], 383.0))
    assert hits.size == 1
    return int(hits[0])


# ---------------------------------------------------------------------------------------------------------
# Cheap checks (no solve).


def test_parse_names():
    assert parse_name("ms02", 3) == ("ms0", 1)
    assert parse_name("r1", 3) == ("r", 0)
    assert parse_name("thrust3", 3) == ("thrust_vac", 2)
    assert parse_name("mp12_scale", 3) == ("mp12_scale", None)
    with pytest.raises(ValueError, match="unknown sweep parameter"):
        parse_name("mass2", 3)
    with pytest.raises(ValueError, match="stage 4 does not exist"):
        parse_name("r4", 3)


def test_values_replace_every_vehicle(tp):
    base = VehicleValues.of(find_vehicle(tp))
    values = values_for(base, ("r2", "ms02", "mp12_scale"), jnp.array([0.2, 500.0, 1.5]))
    case = set_vehicle_values(tp, values)
    vehicles = [
        v
        for v in jax.tree_util.tree_leaves(case, is_leaf=lambda x: isinstance(x, Vehicle))
        if isinstance(v, Vehicle)
    ]
    # One per phase's dynamics (7), and one in the VehicleData of each bound boundary-constraint method
    # (problem.equality and problem.inequality both carry the VLM1Constraints module).
    assert len(vehicles) == len(tp.problem.phases) + 2
    for v in vehicles:
        np.testing.assert_array_equal(v.r, [0.141, 0.2, 0.0])
        np.testing.assert_array_equal(v.ms0, [0.0, 500.0, float(base.ms0[2])])
        np.testing.assert_array_equal(v.mp_ref, np.asarray(base.mp_ref) * [1.5, 1.5, 1.0])
    assert jax.tree_util.tree_structure(case) == jax.tree_util.tree_structure(tp)


def test_cli_parsing():
    name, values = parse_axis("r2=0.12:0.15:4")
    assert name == "r2"
    np.testing.assert_allclose(values, [0.12, 0.13, 0.14, 0.15])
    assert parse_axis("ms02=300,383")[1].tolist() == [300.0, 383.0]
    for bad in ("r2", "r2=", "r2=0.1:0.2", "r2=a,b", "r2=0.1:0.2:0"):
        with pytest.raises(argparse.ArgumentTypeError):
            parse_axis(bad)
    parser = argparse.ArgumentParser()
    add_sweep_subparser(parser.add_subparsers(dest="command"))
    args = parser.parse_args(
        ["sweep", "vlm1", "--grid", "r2=0.13,0.14", "--grid", "ms02=383", "--segments", "4"]
    )
    assert [n for n, _ in args.grid] == ["r2", "ms02"] and args.segments == 4 and args.scenario == "2"
    assert callable(args.handler)


def test_summary_rates():
    # Solving alone and the whole command: a warm 144-case sweep that solves in 10 s of a 15 s command.
    assert rates(144, 10.0, 15.0) == ", 864 cases per minute of solving, 576 per minute for the whole command"
    assert rates(0, 0.0, 3.0) == ""  # every batch came from the checkpoints


def test_bad_arguments():
    with pytest.raises(ValueError, match="unknown sweep parameter"):
        sweep_vlm1(SCENARIO, {"mass2": [1.0]}, segments=SEGMENTS)
    with pytest.raises(ValueError, match="empty"):
        sweep_vlm1(SCENARIO, {}, segments=SEGMENTS)
    with pytest.raises(ValueError, match="warm_start"):
        sweep_vlm1(SCENARIO, {"r2": [0.13]}, segments=SEGMENTS, warm_start="neighbour")
    with pytest.raises(ValueError, match="runner='processes'"):
        sweep_vlm1(SCENARIO, {"r2": [0.13]}, segments=SEGMENTS, runner="processes")
    for bad in (0, 1.5, True):
        with pytest.raises(ValueError, match="workers"):
            sweep_vlm1(SCENARIO, {"r2": [0.13]}, segments=SEGMENTS, workers=bad)
    # A builder function needs its nominal values; the names of the grid must be among them.
    with pytest.raises(ValueError, match="nominal"):
        sj.sweep(lambda v: None, {"g": [9.0]})
    with pytest.raises(ValueError, match="unknown sweep parameter 'h'"):
        sj.sweep(lambda v: None, {"h": [9.0]}, nominal={"g": 9.8})


# ---------------------------------------------------------------------------------------------------------
# The sweep itself (one base solve, two batches).


@pytest.mark.slow
def test_sweep_table(swept):
    out, result = swept
    n = int(np.prod([len(v) for v in GRID.values()]))
    csv_path = next(p for p in result.files if p.suffix == ".csv")
    with open(csv_path) as f:
        rows = list(csv.reader(f))
    assert rows[0] == list(result.columns)
    assert rows[0][1:3] == ["r2", "ms02"] and "dpayload_dr2" in rows[0] and "dpayload_dms02" in rows[0]
    for required in (
        "payload_kg",
        "mp1_kg",
        "mp2_kg",
        "cycles",
        "status",
        "converged",
        "altitude_err_m",
        "speed_err_m_s",
        "inclination_err_deg",
        "objective",
        "dobjective_dr2",
        "P",
        "Q",
    ):
        assert required in rows[0]
    assert len(rows) == n + 1
    status = rows[0].index("status")
    assert all(row[status] in MESSAGES for row in rows[1:])  # every case has a status, none dropped
    npz = np.load(next(p for p in result.files if p.suffix == ".npz"))
    assert npz["payload_kg"].shape == (n,) and npz["z"].shape[0] == n
    assert all(p.exists() for p in result.files) and any(p.suffix == ".png" for p in result.files)
    # On this grid every case converges from the nominal optimum; the re-simulated orbit errors are finite
    # (large on 5 segments: they measure the mesh, not the sweep).
    assert result.converged.all(), result.table["status"]
    for col in ("altitude_err_m", "speed_err_m_s", "inclination_err_deg"):
        assert np.all(np.isfinite(result.table[col]))
    assert np.allclose(result.table["mp1_kg"] + result.table["mp2_kg"], 24080.0, rtol=1e-9)  # Eq. 28


@pytest.mark.slow
def test_payload_falls_with_structure(swept):
    _, result = swept
    payload = result.grid("payload_kg")  # (r2, ms02)
    assert np.all(np.diff(payload, axis=0) < 0), payload  # heavier stage-2 structure ratio
    assert np.all(np.diff(payload, axis=1) < 0), payload  # heavier stage-2 fixed structure
    assert np.all(result.grid("dpayload_dr2") < 0) and np.all(result.grid("dpayload_dms02") < 0)


@pytest.mark.slow
def test_nominal_point_reproduces_single_solve(swept):
    _, result = swept
    i = _nominal_index(result)
    # The base solve is the single jitted solve from the default guess; the grid's nominal case is the
    # vmapped solve warm-started at its optimum. Both stop at Q <= 1e-10, which moves the payload by far
    # less than the 0.1 kg asked for.
    assert abs(result.table["payload_kg"][i] - result.nominal["payload_kg"]) < 0.1


@pytest.mark.slow
def test_resume_recomputes_nothing(swept, family):
    out, result = swept
    log = out / "checkpoints" / result.key / "computed.log"
    before = log.read_text().split()
    assert sorted(before) == ["0", "1"]
    again = sweep_vlm1(
        SCENARIO, GRID, segments=SEGMENTS, batch=BATCH, out=out, progress=False, figures=False, runner="vmap"
    )
    assert again.key == result.key
    assert again.computed_batches == ()
    assert log.read_text().split() == before  # no batch solved, by the log of computed batch ids
    assert again.compile_s == 0.0  # nothing was even compiled
    np.testing.assert_array_equal(again.table["payload_kg"], result.table["payload_kg"])
    # Other arguments, other key: nothing is reused across configurations.
    other = {"r2": GRID["r2"], "ms02": [383.0, 434.0]}
    names, axes, _ = full_factorial(other)
    assert sweep_key(family, names, axes, BATCH, "nominal", vlm1_solver()) != result.key
    # The same grid over another mesh is another family, so another key.
    names, axes, _ = full_factorial(GRID)
    assert sweep_key(family, names, axes, BATCH, "nominal", vlm1_solver()) == result.key
    coarser = vlm1_family(SCENARIO, "collocation", SEGMENTS - 1)
    assert sweep_key(coarser, names, axes, BATCH, "nominal", vlm1_solver()) != result.key


@pytest.mark.slow
def test_interrupted_sweep_resumes_missing_batch(swept, tmp_path):
    out, result = swept
    folder = tmp_path / "checkpoints" / result.key
    folder.mkdir(parents=True)
    source = out / "checkpoints" / result.key
    for name in ("base.npz", "batch_00000.npz"):
        (folder / name).write_bytes((source / name).read_bytes())  # batch 1 "lost" in the interruption
    (folder / "batch_00001.npz.123.tmp").write_bytes(b"half-written")
    again = sweep_vlm1(
        SCENARIO,
        GRID,
        segments=SEGMENTS,
        batch=BATCH,
        out=tmp_path,
        progress=False,
        figures=False,
        runner="vmap",
    )
    assert again.computed_batches == (1,)
    assert (folder / "computed.log").read_text().split() == ["1"]
    np.testing.assert_allclose(again.table["payload_kg"], result.table["payload_kg"], rtol=0, atol=1e-9)


@pytest.mark.slow
def test_batch_equals_loop_of_single_solves(swept, family):
    out, result = swept
    z0 = jnp.asarray(np.load(out / "checkpoints" / result.key / "base.npz")["z"])
    run, _ = compile_case(family, family.row(), z0, vlm1_solver())
    for i, row in enumerate(result.values):
        r = run(family.row(dict(zip(result.names, row, strict=True))), z0)
        assert int(r.status) == result.status_codes[i]
        assert int(r.cycles) == result.table["cycles"][i]
        # Same arithmetic, batched or not: agreement to round-off, well inside the solver tolerance.
        assert abs(float(r.outputs["payload_kg"]) - result.table["payload_kg"][i]) < 1e-6
        np.testing.assert_allclose(np.asarray(r.z), result.z[i], rtol=0, atol=1e-8)


@pytest.mark.slow
def test_a_case_is_two_programs_that_a_fresh_lookup_loads(swept, family):
    # A case is its solve and what is derived from its optimum, two programs compiled side by side; with
    # neither in this process's memory, both come from the cache and give the same case, bit for bit.
    out, result = swept
    z0 = jnp.asarray(np.load(out / "checkpoints" / result.key / "base.npz")["z"])
    row = family.row(dict(zip(result.names, result.values[-1], strict=True)))
    with _cache.recorded_programs([]) as first:
        run, _ = compile_case(family, family.row(), z0, vlm1_solver())
    before = run(row, z0)
    _cache._memory.clear()
    with _cache.recorded_programs([]) as again:
        run, seconds = compile_case(family, family.row(), z0, vlm1_solver())
    after = run(row, z0)
    assert sorted(r[0] for r in first) == sorted(r[0] for r in again) == ["sweep_extras", "sweep_optimum"]
    assert {r[1] for r in again} == {"loaded"}, again
    assert seconds > 0.0  # loading is reported, not the 0 of a program already in memory
    for a, b in zip(jax.tree.leaves(before), jax.tree.leaves(after), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert int(after.status) == result.status_codes[-1]
    np.testing.assert_allclose(float(after.outputs["payload_kg"]), result.table["payload_kg"][-1], atol=1e-6)


def _threads_sweep(out, warm_start):
    """The swept grid again with the threads runner on two threads, from `warm_start`."""
    return sweep_vlm1(
        SCENARIO,
        GRID,
        segments=SEGMENTS,
        batch=BATCH,
        out=out,
        progress=False,
        figures=False,
        runner="threads",
        workers=2,
        warm_start=warm_start,
    )


@pytest.mark.slow
def test_threads_runner_gives_the_vmapped_table(swept, tmp_path):
    # The single-case program (the nominal solve's) on two threads, each taking the next case when its
    # last is done: the same cases as the vmapped batch, to round-off (flat and nested loops, batched and
    # single arithmetic), and the same cycles.
    _, result = swept
    threads = _threads_sweep(tmp_path, "nominal")
    assert threads.runner == "threads" and result.runner == "vmap"
    assert threads.key != result.key  # the runners' batches are never mixed on a resume
    assert threads.cases_solved == result.cases_solved == len(result.values)
    np.testing.assert_array_equal(threads.status_codes, result.status_codes)
    np.testing.assert_array_equal(threads.table["cycles"], result.table["cycles"])
    np.testing.assert_allclose(threads.table["payload_kg"], result.table["payload_kg"], rtol=0, atol=1e-6)
    np.testing.assert_allclose(threads.z, result.z, rtol=0, atol=1e-8)
    np.testing.assert_allclose(threads.table["dpayload_dr2"], result.table["dpayload_dr2"], rtol=1e-6)
    # On this one-device CPU "auto" picks the threads.
    assert sj.sweeps.resolve_runner("auto") == "threads"
    assert sj.sweeps.resolve_runner("vmap") == "vmap"


@pytest.mark.slow
def test_chained_warm_starts_agree_with_the_nominal_ones(swept, tmp_path):
    # The threads runner's default: along each grid line of a batch (here ms02, 2 cases per line), a case
    # starts from the optimum of the one before it. The first case of a line starts from the nominal
    # optimum, as in the vmapped table, so it is that case to round-off; the second is the same optimum to
    # the solver's tolerance (eps_Q = 1e-8), reached in no more cycles.
    _, result = swept
    chained = _threads_sweep(tmp_path, "chain")
    assert chained.runner == "threads" and chained.key != result.key
    assert np.all(chained.status_codes == 0), chained.status_codes
    first = np.arange(0, len(result.values), len(GRID["ms02"]))
    np.testing.assert_array_equal(chained.table["cycles"][first], result.table["cycles"][first])
    np.testing.assert_allclose(
        chained.table["payload_kg"][first], result.table["payload_kg"][first], rtol=0, atol=1e-6
    )
    np.testing.assert_allclose(chained.table["payload_kg"], result.table["payload_kg"], rtol=0, atol=1e-4)
    assert chained.table["cycles"].sum() <= result.table["cycles"].sum()
    with pytest.raises(ValueError, match="runner='threads'"):
        sweep_vlm1(SCENARIO, GRID, segments=SEGMENTS, batch=BATCH, runner="vmap", warm_start="chain")
    # "auto" chains only with two chains or more per batch on average: this grid has three in two batches
    # (lines of two cases in batches of four), 12 x 12 in batches of 32 fifteen in five.
    assert sj.sweeps._sweep._chains(6, BATCH, 2) == 3
    assert sj.sweeps._sweep._chains(144, 32, 12) == 15


@pytest.mark.slow
def test_sensitivities_against_finite_differences(swept, family, tp):
    out, result = swept
    base = VehicleValues.of(find_vehicle(tp))
    z0 = jnp.asarray(np.load(out / "checkpoints" / result.key / "base.npz")["z"])
    names = ("ms01", "ms02", "r1", "r2")
    row0 = family.row()
    index = [family.names().index(n) for n in names]
    assert np.allclose(row0[index], [nominal_value(base, n) for n in names])
    # The re-solves use the sweep's own solver (Q <= 1e-8), so they run the single-case program that the
    # sweep compiled. (On 4 segments the r2 + 0.002 case sits where the Jacobian jumps, a kink of the
    # piecewise model, and cannot reach 1e-10; on this mesh every re-solve below converges.)
    run, _ = compile_case(family, row0, z0, vlm1_solver())
    nominal = run(row0, z0)
    steps = {"ms01": 20.0, "ms02": 20.0, "r1": 0.002, "r2": 0.002}

    envelope = family.payload_derivatives(nominal.sensitivities)[index]
    for j, name in enumerate(names):
        h = np.eye(row0.size)[index[j]] * steps[name]
        plus = run(row0 + h, nominal.z)
        minus = run(row0 - h, nominal.z)
        assert bool(plus.success) and bool(minus.success)
        fd = (float(plus.outputs["payload_kg"]) - float(minus.outputs["payload_kg"])) / (2 * steps[name])
        # Central differences: truncation O(h^2 P''') and solver noise (payload to ~1e-6 kg over a change
        # of several kg) are both far below the 2 % asked for.
        assert abs(envelope[j] - fd) <= 0.02 * abs(fd), (name, envelope[j], fd)
    # The public single-solve function gives the same numbers from an OCPSolution-like record.
    solution = types.SimpleNamespace(
        transcribed=tp, z=nominal.z, result=types.SimpleNamespace(multipliers=nominal.multipliers)
    )
    sens = payload_sensitivities(solution, names)
    np.testing.assert_allclose([sens[n] for n in names], envelope, rtol=1e-9)
    # And the sweep's CSV column at the nominal point agrees.
    i = _nominal_index(result)
    np.testing.assert_allclose(result.table["dpayload_dr2"][i], sens["r2"], rtol=1e-3)


# The sharding is the engine's, whatever the family: a brachistochrone family (g varies) keeps the
# two-device process to small programs. It solves one batch unsharded (on the first device) and sharded.
_SHARDED = textwrap.dedent(
    """
    import sys
    import equinox as eqx
    import jax
    import numpy as np
    import stagejax as sj
    from stagejax.nlp import ESGRA
    from stagejax.scenarios.textbook import brachistochrone as B
    from stagejax.sweeps import FunctionFamily, solve_batch

    assert len(jax.devices()) == 2, jax.devices()
    tp0 = sj.transcribe(B.brachistochrone_problem(), sj.HermiteSimpson(segments=10))

    def build(v):
        return eqx.tree_at(lambda tp: tp.problem.phases[0].dynamics.g, tp0, v["g"])

    family = FunctionFamily(build, (("g", B.G),))
    rows = np.array([[9.0], [9.5], [10.5], [11.0]])
    z0 = np.tile(np.asarray(tp0.guess()), (4, 1))
    one = solve_batch(family, rows, z0, ESGRA(), shard=False)
    two = solve_batch(family, rows, z0, ESGRA(), shard=True)
    np.savez(sys.argv[1], devices_one=np.asarray(sorted(d.id for d in one.z.sharding.device_set)),
             devices=np.asarray(sorted(d.id for d in two.z.sharding.device_set)),
             **{f"{k}_{tag}": np.asarray(getattr(r, k))
                for k in ("z", "objective", "status", "success", "cycles")
                for tag, r in (("one", one), ("two", two))})
    """
)


def test_sharded_batch_equals_unsharded(tmp_path):
    script = tmp_path / "sharded.py"
    script.write_text(_SHARDED)
    env = dict(
        os.environ,
        XLA_FLAGS=f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count=2",
        JAX_PLATFORMS="cpu",
    )
    done = subprocess.run(
        [sys.executable, str(script), str(tmp_path / "out.npz")],
        env=env,
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    r = np.load(tmp_path / "out.npz")
    assert r["devices"].tolist() == [0, 1]  # the sharded batch really lives on both devices
    assert r["devices_one"].tolist() == [0]
    assert r["success_one"].all(), r["status_one"]
    np.testing.assert_array_equal(r["status_two"], r["status_one"])
    np.testing.assert_array_equal(r["cycles_two"], r["cycles_one"])
    # The partitioned program does the same per-case arithmetic; a different reduction order inside XLA
    # could change the last bits, so compare to round-off rather than bit for bit.
    np.testing.assert_allclose(r["objective_two"], r["objective_one"], rtol=1e-12)
    np.testing.assert_allclose(r["z_two"], r["z_one"], rtol=0, atol=1e-9)
    # The cases differ (t* ~ 1/sqrt(g)), so a batch that solved one case four times would not pass.
    assert len(set(np.round(r["objective_one"], 9))) == 4


@pytest.mark.slow
def test_optax_design_against_sweep(swept):
    out, result = swept
    z_nominal = np.load(out / "checkpoints" / result.key / "base.npz")["z"]
    scales = np.array(DESIGN_SCALES)
    curve = sweep_vlm1(
        SCENARIO, {"mp12_scale": scales}, segments=SEGMENTS, batch=BATCH, warm_start=z_nominal, progress=False
    )
    assert curve.converged.all(), curve.table["status"]
    merit = curve.table["payload_kg"] / (scales * 24080.0)
    s_sweep = sweep_optimum(scales, merit, curve.converged)
    design = optimize_propellant_scale(
        s0=1.0,
        steps=DESIGN_STEPS,
        learning_rate=0.05,
        scenario=SCENARIO,
        objective="payload_per_propellant",
        segments=SEGMENTS,
        z0=z_nominal,
    )
    assert design.converged
    # The sweep's maximiser is a parabola through three samples 0.1 apart (error a fraction of the spacing);
    # adam with a decaying step ends within a few hundredths of the optimum. Half the spacing covers both.
    assert abs(design.scale - s_sweep) < 0.05, (design.scale, s_sweep, merit, design.history)
    # And the design is at least as good as every sampled point, up to the curvature over that distance.
    assert design.merit >= merit.max() * (1 - 1e-3)


@pytest.mark.parametrize("failed", [(), (4,)], ids=["all-converged", "one-failed"])
def test_figures_draw_contours_and_mark_failures(tmp_path, monkeypatch, failed):
    # A fake 3 x 3 result (no solve): the contour must be drawn whether or not a case failed (with none
    # failed, numpy's mask is the scalar `nomask`), and a failed case is masked out, not interpolated.
    import matplotlib.axes

    from stagejax.sweeps._figures import sweep_figures

    calls = []
    original = matplotlib.axes.Axes.contourf

    def counting(self, X, Y, Z, *args, **kwargs):
        calls.append(np.ma.getmaskarray(Z).copy())
        return original(self, X, Y, Z, *args, **kwargs)

    monkeypatch.setattr(matplotlib.axes.Axes, "contourf", counting)
    axes = (np.array([0.12, 0.13, 0.14]), np.array([350.0, 400.0, 450.0]))
    payload = 300.0 - 1000.0 * axes[0][:, None] - 0.2 * axes[1][None, :]
    converged = np.ones(9, bool)
    converged[list(failed)] = False
    result = types.SimpleNamespace(
        axes=axes,
        names=("r2", "ms02"),
        shape=(3, 3),
        label="VLM-1 scenario 2",
        converged=converged,
        table={"payload_kg": payload.ravel(), "split": np.full(9, 0.2)},
    )
    family = VLM1Family.__new__(VLM1Family)  # its figure choices need no problem
    paths = sweep_figures(result, tmp_path / "fake", family.figure_columns(), family.axis_label)
    assert [p.name for p in paths] == ["fake_payload.png", "fake_split.png"]
    assert len(calls) == 2
    assert calls[0].ravel().tolist() == [i in failed for i in range(9)]


def test_family_rows_and_names(family):
    names = family.names()
    assert names[:3] == ("ms01", "ms02", "ms03") and names[-1] == "mp12_scale" and len(names) == 16
    row = family.row({"r2": 0.2, "mp12_scale": 1.5})
    nominal = family.row()
    assert row[names.index("r2")] == 0.2 and row[names.index("mp12_scale")] == 1.5
    changed = np.flatnonzero(row != nominal)
    assert sorted(names[i] for i in changed) == ["mp12_scale", "r2"]
    with pytest.raises(ValueError, match="unknown sweep parameter"):
        family.row({"mass2": 1.0})


@pytest.mark.parametrize(
    "method", [sj.HermiteSimpson(segments=10), sj.MultipleShooting(segments=10)], ids=["hs", "ms"]
)
def test_generic_sweep_against_the_analytic_brachistochrone(method):
    # Not VLM-1: a builder function that changes g in a transcribed brachistochrone. Time scales as
    # 1/sqrt(g) for fixed end points, so t* sqrt(g) is one constant over the grid (the mesh error too is
    # scale-free) and dt*/dg = -t*/(2 g) exactly; the envelope-theorem column must give that derivative.
    # Multiple shooting's defects have no reverse mode, so its column comes from forward mode.
    tp0 = sj.transcribe(B.brachistochrone_problem(), method)

    def build(v):
        return eqx.tree_at(lambda tp: tp.problem.phases[0].dynamics.g, tp0, v["g"])

    grid = {"g": [9.0, B.G, 11.0]}
    result = sj.sweep(build, grid, nominal={"g": B.G}, warm_start="guess", progress=False)
    assert result.converged.all(), result.table["status"]
    g, t = result.table["g"], result.table["objective"]
    # The solves stop at Q <= 1e-10: the optimal time is then good to ~1e-9 relative.
    np.testing.assert_allclose(t * np.sqrt(g), t[1] * np.sqrt(g[1]), rtol=1e-8)
    np.testing.assert_allclose(t[1], B.PUBLISHED_TIME, atol=1e-3)  # the 10-segment mesh
    np.testing.assert_allclose(result.table["dobjective_dg"], -t / (2 * g), rtol=1e-5)
    assert result.columns[:3] == ("case", "g", "objective")
