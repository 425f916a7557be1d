"""Scenarios: vehicle data files and the builders that turn them into problems.

Names are imported on first use (stagejax/_lazy.py); the optax design loops (`vlm1_design`) so import optax
only when they are used."""

from .._lazy import exports as _exports

__all__, __getattr__, __dir__ = _exports(
    __name__,
    {
        ".ascent": ("AscentGuess", "ascent_problem"),
        ".vehicle_data": ("VehicleData", "load_vehicle_data"),
        ".vlm1": ("SCENARIOS", "VLM1Guess", "solve_vlm1", "vlm1_problem"),
        ".vlm1_sweep": ("VLM1Family", "payload_sensitivities", "sweep_vlm1", "vlm1_family"),
        ".vlm1_design": ("optimize_propellant_scale", "optimize_stage2_propellant"),
    },
)
