"""benchmarks/hlo_passes.py reads XLA's pass log: a written log of two modules compiled in two threads."""

import importlib.util
from pathlib import Path

import pytest

_PATH = Path(__file__).resolve().parents[1] / "benchmarks" / "hlo_passes.py"
_SPEC = importlib.util.spec_from_file_location("hlo_passes", _PATH)
hlo_passes = importlib.util.module_from_spec(_SPEC)
_SPEC.loader.exec_module(hlo_passes)

# The format of XLA's log lines (glog prefix, thread id, source location); the two threads interleave.
_LOG = """\
I1225 11:34:55 101 p.cc:1] Running HLO pass pipeline on module jit_flat: simplification
I1225 11:34:55 101 p.cc:1]   HLO pass zero_sized_hlo_elimination
I1225 11:34:55 101 p.cc:1]   Number of instructions: 100
I1225 11:34:55 202 p.cc:1] Running HLO pass pipeline on module jit_stage: simplification
I1225 11:34:55 202 p.cc:1]   HLO pass algsimp
I1225 11:34:55 101 p.cc:1] HLO pass: zero_sized_hlo_elimination time: 18 ms (18000 us)
I1225 11:34:55 101 p.cc:1]   HLO pass while-loop-invariant-code-motion
I1225 11:34:55 202 p.cc:1]   Number of instructions: 7
I1225 11:34:55 101 p.cc:1]   Number of instructions: 100
I1225 11:34:55 202 p.cc:1] HLO pass: algsimp time: 250 us (250 us)
I1225 11:34:55 101 p.cc:1] HLO pass: while-loop-invariant-code-motion time: 1.5 s (1500000 us)
I1225 11:34:55 101 p.cc:1]   HLO pass tuple-simplifier
I1225 11:34:55 202 p.cc:1]   HLO pass dce
I1225 11:34:55 101 p.cc:1]   Number of instructions: 400
I1225 11:34:55 101 p.cc:1] Running HLO pass pipeline on module jit_flat: simplification
"""


def test_passes_are_timed_per_module_and_a_growth_is_put_on_the_pass_that_ran_before():
    flat, stage = hlo_passes.parse(_LOG.splitlines(keepends=True), jumps=50)
    assert (flat.name, stage.name) == ("jit_flat", "jit_stage")
    assert flat.pass_s.keys() == {"zero_sized_hlo_elimination", "while-loop-invariant-code-motion"}
    assert flat.pass_s["zero_sized_hlo_elimination"] == pytest.approx(0.018)
    assert flat.pass_s["while-loop-invariant-code-motion"] == pytest.approx(1.5)
    assert stage.pass_s == {"algsimp": pytest.approx(0.00025)}
    assert (flat.rounds, stage.rounds) == (2, 1)
    assert (flat.first, flat.last, stage.first, stage.last) == (100, 400, 7, 7)
    # The count is printed when a pass starts: 100 -> 400 is the doing of the pass this thread ran before
    # (not of the pass the other thread started in between).
    assert flat.jumps == [("simplification", "while-loop-invariant-code-motion", 100, 400)]
    assert stage.jumps == []
