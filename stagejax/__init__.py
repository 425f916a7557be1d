"""stagejax: JAX-native staging and trajectory optimization of multistage launch vehicles.

Importing stagejax changes two process-wide settings, on purpose (docs/API.md, "Importing stagejax"):

- JAX's float64 mode is turned on: the NLPs it solves are ill-conditioned enough (cond(A A^T) ~ 1e10)
  and its tolerances tight enough (P <= 1e-20) that single precision cannot converge them, and the mode
  has to be on before any array is created.
- OPENBLAS_NUM_THREADS is set to 1 unless it is already set (below).
"""

import os as _os

# ESGRA factorises dense matrices of up to m ~ 1300 rows many times per solve; on a few shared cores a
# multi-threaded OpenBLAS spends its time waiting for cores on these sizes (a large factor slower:
# benchmarks/results/2026-12-14-openblas-threads.md). OpenBLAS reads the variable when it is loaded, so
# a value the user exported before starting Python wins.
_os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import jax as _jax  # noqa: E402

_jax.config.update("jax_enable_x64", True)

from ._differentiate import Optimum as Optimum  # noqa: E402
from ._differentiate import minimize_transcribed as minimize_transcribed  # noqa: E402
from ._differentiate import solve_transcribed as solve_transcribed  # noqa: E402
from ._solve import OCPSolution as OCPSolution  # noqa: E402
from ._solve import Resimulation as Resimulation  # noqa: E402
from ._solve import simulate as simulate  # noqa: E402
from ._solve import solve as solve  # noqa: E402
from .nlp import ESGRA as ESGRA  # noqa: E402
from .nlp import LBFGS as LBFGS  # noqa: E402
from .nlp import NLP as NLP  # noqa: E402
from .nlp import BacktrackingStep as BacktrackingStep  # noqa: E402
from .nlp import DenseGram as DenseGram  # noqa: E402
from .nlp import Flat as Flat  # noqa: E402
from .nlp import FletcherReeves as FletcherReeves  # noqa: E402
from .nlp import GradientFallback as GradientFallback  # noqa: E402
from .nlp import History as History  # noqa: E402
from .nlp import ImplicitAdjoint as ImplicitAdjoint  # noqa: E402
from .nlp import Multipliers as Multipliers  # noqa: E402
from .nlp import Nested as Nested  # noqa: E402
from .nlp import ProjectedGradient as ProjectedGradient  # noqa: E402
from .nlp import QuadraticStep as QuadraticStep  # noqa: E402
from .nlp import Solution as Solution  # noqa: E402
from .nlp import Status as Status  # noqa: E402
from .nlp import StructuredGram as StructuredGram  # noqa: E402
from .nlp import TargetContinuation as TargetContinuation  # noqa: E402
from .nlp import minimize as minimize  # noqa: E402
from .problem import Boundary as Boundary  # noqa: E402
from .problem import Constant as Constant  # noqa: E402
from .problem import Free as Free  # noqa: E402
from .problem import GravityTurn as GravityTurn  # noqa: E402
from .problem import Linear as Linear  # noqa: E402
from .problem import Parameter as Parameter  # noqa: E402
from .problem import Phase as Phase  # noqa: E402
from .problem import Problem as Problem  # noqa: E402
from .scenarios import payload_sensitivities as payload_sensitivities  # noqa: E402
from .scenarios import sweep_vlm1 as sweep_vlm1  # noqa: E402
from .sweeps import sweep as sweep  # noqa: E402
from .transcription import HermiteSimpson as HermiteSimpson  # noqa: E402
from .transcription import MultipleShooting as MultipleShooting  # noqa: E402
from .transcription import PhaseTrajectory as PhaseTrajectory  # noqa: E402
from .transcription import Trajectory as Trajectory  # noqa: E402
from .transcription import TranscribedProblem as TranscribedProblem  # noqa: E402
from .transcription import transcribe as transcribe  # noqa: E402
