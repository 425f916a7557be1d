"""Where XLA's compile of a program goes: its HLO passes, from XLA's own log.

Run any command with XLA's pass log on, then read the log with this script:

    TF_CPP_MIN_LOG_LEVEL=0 TF_CPP_VMODULE=hlo_pass_pipeline=2 python my_script.py 2> passes.log
    python benchmarks/hlo_passes.py passes.log                 # the modules, largest pass time first
    python benchmarks/hlo_passes.py passes.log --module jit_flat --jumps 2000

For each compiled module (XLA names it after the jitted function: `jit_flat` for the programs of
`stagejax._cache.compile_program`) it prints the summed time of its passes, the passes that took longest,
how many times the "simplification" pipeline (XLA's fixed point of algebraic and loop simplifications) ran,
and, with --jumps N, every pass after which the module's instruction count changed by more than N. Modules
compiled at the same time in several threads (a solve and the guess's integration) are told apart by the
thread id of each log line. XLA prints a module's instruction count when a pass starts, so the change is
attributed to the pass that ran before that print.
"""

from __future__ import annotations

import argparse
import collections
import re

_UNITS = {"us": 1e-6, "ms": 1e-3, "s": 1.0}
_PIPELINE = re.compile(r"Running HLO pass pipeline on module (\S+): (.+)$")
_START = re.compile(r"^\s+HLO pass (\S+)$")
_TIME = re.compile(r"HLO pass: (\S+) time: ([\d.]+) (us|ms|s) ")
_COUNT = re.compile(r"Number of instructions: (\d+)")
# The first pipeline of XLA's compile of a module (jaxlib 0.10).
_FIRST_PIPELINE = "async-collective"


class _Module:
    def __init__(self, name: str):
        self.name = name
        self.pass_s = collections.Counter()
        self.rounds = 0
        self.first = None
        self.last = None
        self.jumps = []


def parse(lines, jumps: int | None = None) -> list[_Module]:
    """The modules of a pass log, in the order they were first met."""
    modules: list[_Module] = []
    latest: dict[tuple[str, str], _Module] = {}  # (thread id, module name) -> its latest compile
    current: dict[str, tuple[_Module, str]] = {}  # thread id -> (module, pipeline)
    running: dict[str, str] = {}  # thread id -> the pass that started last
    before: dict[str, str | None] = {}  # thread id -> the pass that started before it (ran last)
    for line in lines:
        fields = line.split(maxsplit=3)
        if len(fields) < 4:
            continue
        tid, text = fields[2], fields[3].split("] ", 1)[-1].rstrip("\n")
        m = _PIPELINE.search(text)
        if m:
            key, pipeline = (tid, m.group(1)), m.group(2).strip()
            # A compile starts with the "async-collective" pipeline: a module of the same name compiled
            # again in the same thread is a new entry.
            if key not in latest or pipeline == _FIRST_PIPELINE:
                latest[key] = _Module(m.group(1))
                modules.append(latest[key])
            module = latest[key]
            current[tid] = (module, pipeline)
            if pipeline == "simplification":
                module.rounds += 1
            continue
        if tid not in current:
            continue
        module, pipeline = current[tid]
        m = _START.match(text)
        if m:
            before[tid], running[tid] = running.get(tid), m.group(1)
            continue
        m = _TIME.search(text)
        if m:
            module.pass_s[m.group(1)] += float(m.group(2)) * _UNITS[m.group(3)]
            continue
        m = _COUNT.search(text)
        if m:
            n = int(m.group(1))
            if module.first is None:
                module.first = n
            if jumps is not None and module.last is not None and abs(n - module.last) > jumps:
                module.jumps.append((pipeline, before.get(tid), module.last, n))
            module.last = n
    return modules


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("log", help="the stderr of a run with the pass log on (see above)")
    ap.add_argument("--module", help="only the modules whose name starts with this")
    ap.add_argument("--top", type=int, default=10, help="passes listed per module")
    ap.add_argument("--modules", type=int, default=5, help="modules listed (largest pass time first)")
    ap.add_argument("--jumps", type=int, help="list the passes that changed the instruction count by more")
    args = ap.parse_args()
    with open(args.log, errors="replace") as f:
        modules = parse(f, args.jumps)
    if args.module:
        modules = [m for m in modules if m.name.startswith(args.module)]
    # Pipelines nest (a pipeline's time includes its passes'), so the total is of the passes only: names
    # that never start a pipeline.
    pipelines = {"simplification", "post_scatter_expansion_simplification"}
    modules.sort(key=lambda m: -sum(v for k, v in m.pass_s.items() if k not in pipelines))
    for module in modules[: args.modules]:
        total = sum(v for k, v in module.pass_s.items() if k not in pipelines)
        print(
            f"{module.name}: passes {total:.2f} s, instructions {module.first} -> {module.last}, "
            f"simplification rounds {module.rounds}"
        )
        for name, seconds in module.pass_s.most_common(args.top):
            print(f"  {seconds:7.2f} s  {name}")
        for pipeline, name, before, after in module.jumps:
            print(f"  {pipeline:>28s} / {name}: {before} -> {after} instructions")


if __name__ == "__main__":
    main()
