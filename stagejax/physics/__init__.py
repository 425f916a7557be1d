"""stagejax.physics: Earth and J2 gravity, US 1976 atmosphere, aerodynamics, mass model, dynamics."""

from .aero import AxialAerodynamics as AxialAerodynamics
from .aero import air_flight_path_angle as air_flight_path_angle
from .aero import air_speed as air_speed
from .aero import air_velocity as air_velocity
from .aero import body_axis as body_axis
from .aero import mach_number as mach_number
from .aero import safe_norm as safe_norm
from .atmosphere import Atmosphere as Atmosphere
from .atmosphere import us1976 as us1976
from .dynamics import AscentDynamics as AscentDynamics
from .earth import Earth as Earth
from .earth import j2_gravity as j2_gravity
from .eom import local_frame_rates as local_frame_rates
from .orbit import Orbit as Orbit
from .orbit import orbit_of as orbit_of
from .vehicle import Vehicle as Vehicle
