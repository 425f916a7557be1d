"""stagejax: JAX-native staging and trajectory optimization of multistage launch vehicles.

Importing stagejax enables float64 in JAX: the NLPs it solves are ill-conditioned enough
(cond(A A^T) ~ 1e10) that single precision cannot converge them.
"""

import os as _os

# ESGRA factorises dense m x m matrices (m ~ 1300) many times per solve; a multi-threaded OpenBLAS
# oversubscribes the cores on these sizes (a 1340 x 1340 Cholesky measured 1.9 s threaded against 27 ms
# single-threaded on the 2-core development machine). The variable is read when the LAPACK kernels are
# first used, so it takes effect here unless the user set it before importing stagejax.
_os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import jax as _jax  # noqa: E402

_jax.config.update("jax_enable_x64", True)

from ._solve import OCPSolution as OCPSolution  # noqa: E402
from ._solve import Resimulation as Resimulation  # noqa: E402
from ._solve import simulate as simulate  # noqa: E402
from ._solve import solve as solve  # noqa: E402
from .nlp import ESGRA as ESGRA  # noqa: E402
from .nlp import NLP as NLP  # noqa: E402
from .nlp import History as History  # noqa: E402
from .nlp import Multipliers as Multipliers  # noqa: E402
from .nlp import Solution as Solution  # noqa: E402
from .nlp import Status as Status  # noqa: E402
from .nlp import minimize as minimize  # noqa: E402
from .problem import Constant as Constant  # noqa: E402
from .problem import Free as Free  # noqa: E402
from .problem import GravityTurn as GravityTurn  # noqa: E402
from .problem import Linear as Linear  # noqa: E402
from .problem import Parameter as Parameter  # noqa: E402
from .problem import Phase as Phase  # noqa: E402
from .problem import Problem as Problem  # noqa: E402
from .sweeps import payload_sensitivities as payload_sensitivities  # noqa: E402
from .sweeps import sweep as sweep  # noqa: E402
from .transcription import HermiteSimpson as HermiteSimpson  # noqa: E402
from .transcription import MultipleShooting as MultipleShooting  # noqa: E402
from .transcription import transcribe as transcribe  # noqa: E402
