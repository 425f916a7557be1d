"""Scenarios: vehicle data files and the builders that turn them into problems."""

from .ascent import AscentGuess as AscentGuess
from .ascent import ascent_problem as ascent_problem
from .vehicle_data import VehicleData as VehicleData
from .vehicle_data import load_vehicle_data as load_vehicle_data
from .vlm1 import SCENARIOS as SCENARIOS
from .vlm1 import VLM1Guess as VLM1Guess
from .vlm1 import solve_vlm1 as solve_vlm1
from .vlm1 import vlm1_problem as vlm1_problem
from .vlm1_sweep import VLM1Family as VLM1Family
from .vlm1_sweep import payload_sensitivities as payload_sensitivities
from .vlm1_sweep import sweep_vlm1 as sweep_vlm1
from .vlm1_sweep import vlm1_family as vlm1_family


def __getattr__(name):
    # The optax design loops are imported on first use: optax is not needed to solve.
    if name in ("optimize_propellant_scale", "optimize_stage2_propellant"):
        from . import vlm1_design

        return getattr(vlm1_design, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
