"""stagejax.sweeps: sweeps over the numbers of any problem family, with sensitivities.

`sweep(builder, grid)` solves a full-factorial grid of one problem family (`AbstractFamily`, or a plain
builder function with its nominal values) batch by batch, with checkpoint/resume: by one jitted, vmapped
ESGRA solve per batch sharded over all JAX devices (runner "vmap"), or by the single-case program on a
thread per core (runner "threads", the default on a CPU with one JAX device); every case reports
d f*/d value of each swept name from its multipliers (envelope theorem, `lagrangian_gradient`). The VLM-1
family, its sweep and design loop live in `stagejax.scenarios` (`VLM1Family`, `sweep_vlm1`,
`optimize_propellant_scale`).
"""

from ._distributed import initialize_distributed as initialize_distributed
from ._engine import CaseResult as CaseResult
from ._engine import compile_batch as compile_batch
from ._engine import compile_case as compile_case
from ._engine import solve_batch as solve_batch
from ._family import AbstractFamily as AbstractFamily
from ._family import FunctionFamily as FunctionFamily
from ._sensitivity import lagrangian_gradient as lagrangian_gradient
from ._sweep import SweepResult as SweepResult
from ._sweep import full_factorial as full_factorial
from ._sweep import resolve_runner as resolve_runner
from ._sweep import sweep as sweep
