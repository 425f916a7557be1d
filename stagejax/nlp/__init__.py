"""stagejax.nlp: the NLP container and the ESGRA solver (sequential gradient-restoration, extended)."""

from ._adjoint import ImplicitAdjoint as ImplicitAdjoint
from ._compile import aot_compile as aot_compile
from ._compile import compiler_options as compiler_options
from ._esgra import ESGRA as ESGRA
from ._esgra import GradientFallback as GradientFallback
from ._esgra import minimize as minimize
from ._nlp import NLP as NLP
from ._solution import History as History
from ._solution import Multipliers as Multipliers
from ._solution import Solution as Solution
from ._solution import Status as Status
