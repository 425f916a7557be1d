"""stagejax.sweeps: vmapped technology-level sweeps (ms0, r, Isp, thrust), sensitivities and design loops.

`sweep` solves a full-factorial grid of VLM-1 staging optimizations in batches with one jitted, vmapped
ESGRA solve sharded over all JAX devices, with checkpoint/resume; `payload_sensitivities` gives
d payload*/d theta of one solve from its multipliers (envelope theorem); `optimize_propellant_scale` is an
optax design loop on that gradient.
"""

from ._design import DesignResult as DesignResult
from ._design import optimize_propellant_scale as optimize_propellant_scale
from ._engine import CaseResult as CaseResult
from ._engine import solve_batch as solve_batch
from ._engine import solve_case as solve_case
from ._sensitivity import payload_sensitivities as payload_sensitivities
from ._sweep import SweepResult as SweepResult
from ._sweep import columns as columns
from ._sweep import sweep as sweep
from ._values import VehicleValues as VehicleValues
from ._values import set_vehicle_values as set_vehicle_values
