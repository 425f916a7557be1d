"""Jitted NLP functions and transcribed reference problems shared by the test files.

JAX compiles take seconds, so the jitted functions are module-level (their compile cache is keyed on the
transcribed problem's structure) and the transcriptions, guesses and SLSQP optima are built once per
process (functools.cache), whichever test file asks first.
"""

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import scipy.optimize

from stagejax.scenarios.vlm1 import vlm1_problem
from stagejax.transcription import HermiteSimpson, MultipleShooting, transcribe

from .brachistochrone import brachistochrone_problem

eq = eqx.filter_jit(lambda tp, z: tp.eq(z))
eq_jac = eqx.filter_jit(lambda tp, z: tp.eq_jac(z))
eq_jacfwd = eqx.filter_jit(lambda tp, z: jax.jacfwd(tp.eq)(z))
ineq = eqx.filter_jit(lambda tp, z: tp.ineq(z))
ineq_jac = eqx.filter_jit(lambda tp, z: tp.ineq_jac(z))
objective = eqx.filter_jit(lambda tp, z: tp.objective(z))
objective_grad = eqx.filter_jit(lambda tp, z: jax.grad(tp.objective)(z))

# The VLM-1 scenario-1 Hermite-Simpson equalities get their own jitted function that may trace only once:
# the no-retrace test evaluates it on a second problem whose vehicle data differ in array values only.
vlm1_eq_once = eqx.filter_jit(eqx.debug.assert_max_traces(lambda tp, z: tp.eq(z), max_traces=1))

VLM1_SEGMENTS = 4


def method(kind: str, segments):
    return HermiteSimpson(segments=segments) if kind == "hs" else MultipleShooting(segments=segments)


@functools.cache
def vlm1(scenario: str, kind: str):
    """(transcribed VLM-1 problem with 4 segments per phase, its default guess z0)."""
    tp = transcribe(vlm1_problem(scenario), method(kind, VLM1_SEGMENTS))
    if scenario == "1" and kind == "hs":
        return tp, tp.guess()
    # Every transcription here has 5 state points per phase at the same normalised times, so the one
    # forward-simulated guess (scenario 1, Hermite-Simpson) serves all: decode it and re-encode it in this
    # layout (scenario 2 adds k1 = 1, the value the guess was simulated with).
    tp1, z1 = vlm1("1", "hs")
    d = tp1.decode(z1)
    p = {**d.p, "k1": jnp.asarray(1.0)}
    return tp, tp.encode(d.durations, p, d.law_params, d.states)


@functools.cache
def brachistochrone(kind: str, segments: int = 20):
    """(transcribed brachistochrone, its guess)."""
    tp = transcribe(brachistochrone_problem(), method(kind, segments))
    return tp, tp.guess()


@functools.cache
def brachistochrone_slsqp(kind: str):
    """The brachistochrone solved by scipy SLSQP through this engine's NLP functions: (tp, result)."""
    tp, z0 = brachistochrone(kind)
    bounds = list(zip(np.asarray(tp.lower), np.asarray(tp.upper), strict=True))
    result = scipy.optimize.minimize(
        lambda z: float(objective(tp, z)),
        np.asarray(z0),
        jac=lambda z: np.asarray(objective_grad(tp, z)),
        method="SLSQP",
        constraints=[
            {"type": "eq", "fun": lambda z: np.asarray(eq(tp, z)), "jac": lambda z: np.asarray(eq_jac(tp, z))}
        ],
        bounds=bounds,
        options={"maxiter": 300, "ftol": 1e-12},
    )
    return tp, result
