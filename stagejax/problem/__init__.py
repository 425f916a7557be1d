"""Multi-phase optimal control problems: phases, control laws, parameters, constraints."""

from ._laws import AbstractControlLaw as AbstractControlLaw
from ._laws import Constant as Constant
from ._laws import Free as Free
from ._laws import GravityTurn as GravityTurn
from ._laws import Linear as Linear
from ._problem import Boundary as Boundary
from ._problem import Parameter as Parameter
from ._problem import Phase as Phase
from ._problem import Problem as Problem
from ._simulate import PhaseHistory as PhaseHistory
from ._simulate import simulate_phases as simulate_phases
