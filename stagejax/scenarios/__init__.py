"""Scenarios: vehicle data files and the builders that turn them into problems."""

from .ascent import AscentGuess as AscentGuess
from .ascent import ascent_problem as ascent_problem
from .vehicle_data import VehicleData as VehicleData
from .vehicle_data import load_vehicle_data as load_vehicle_data
from .vlm1 import SCENARIOS as SCENARIOS
from .vlm1 import VLM1Guess as VLM1Guess
from .vlm1 import solve_vlm1 as solve_vlm1
from .vlm1 import vlm1_problem as vlm1_problem
