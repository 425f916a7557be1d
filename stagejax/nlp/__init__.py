"""stagejax.nlp: the NLP container and the ESGRA solver (sequential gradient-restoration, extended)."""

from ._adjoint import ImplicitAdjoint as ImplicitAdjoint
from ._compile import aot_compile as aot_compile
from ._compile import compiler_options as compiler_options
from ._direction import LBFGS as LBFGS
from ._direction import AbstractDirection as AbstractDirection
from ._direction import FletcherReeves as FletcherReeves
from ._direction import ProjectedGradient as ProjectedGradient
from ._esgra import ESGRA as ESGRA
from ._esgra import GradientFallback as GradientFallback
from ._gram_solver import AbstractGram as AbstractGram
from ._gram_solver import DenseGram as DenseGram
from ._gram_solver import StructuredGram as StructuredGram
from ._loop import AbstractLoop as AbstractLoop
from ._loop import Flat as Flat
from ._loop import Nested as Nested
from ._minimize import minimize as minimize
from ._nlp import NLP as NLP
from ._solution import History as History
from ._solution import Multipliers as Multipliers
from ._solution import Solution as Solution
from ._solution import Status as Status
from ._solution import status_code as status_code
from ._solution import status_message as status_message
from ._step_rule import AbstractStepRule as AbstractStepRule
from ._step_rule import BacktrackingStep as BacktrackingStep
from ._step_rule import QuadraticStep as QuadraticStep
