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

from ._lazy import exports as _exports  # noqa: E402

__all__, __getattr__, __dir__ = _exports(
    __name__,
    {
        "._differentiate": ("Optimum", "minimize_transcribed", "solve_transcribed"),
        "._solve": ("OCPSolution", "Resimulation", "simulate", "solve"),
        ".nlp": (
            "ESGRA",
            "LBFGS",
            "NLP",
            "BacktrackingStep",
            "DenseGram",
            "Flat",
            "FletcherReeves",
            "GradientFallback",
            "History",
            "ImplicitAdjoint",
            "Multipliers",
            "Nested",
            "ProjectedGradient",
            "QuadraticStep",
            "Solution",
            "Status",
            "StructuredGram",
            "TargetContinuation",
            "minimize",
        ),
        ".problem": (
            "Boundary",
            "Constant",
            "Free",
            "GravityTurn",
            "Linear",
            "Parameter",
            "Phase",
            "Problem",
        ),
        ".scenarios": ("payload_sensitivities", "sweep_vlm1"),
        ".sweeps": ("sweep",),
        ".transcription": (
            "HermiteSimpson",
            "MultipleShooting",
            "PhaseTrajectory",
            "Trajectory",
            "TranscribedProblem",
            "transcribe",
        ),
    },
)
