"""VLM-1 vehicle design: optax loops over a sizing number, each step a warm-started optimal solve.

`optimize_stage2_propellant` drives the stage-2 propellant factor k2 of the nominal vehicle by `jax.grad`
of the optimal payload through the solve (`solve_transcribed`, the implicit adjoint): a fixed k2 is a
number of the problem, so no multiplier formula is involved; its maximiser is the k2 that scenario 1
finds inside one NLP (k2 free), which makes the pair a check of each other.

`optimize_propellant_scale` uses the envelope-theorem gradient instead. Its design variable is
s = mp12_scale, the factor on the reference propellant of stages 1 and 2 together (both
motors stretched alike; thrust and Isp unchanged, so burn times grow with s). Each evaluation is a full
optimization (trajectory, payload and, in scenarios 1 and 2, the staging split), warm-started from the
previous one. Two figures of merit G(s), to be maximised, whose gradients are exact from dP/ds alone (dP/ds
from the multipliers, `_sensitivity`; no differentiation through the solver):

- "payload_fraction", payload*(s) / m0(s), m0 the lift-off mass (paper Eq. 18), scenario "nominal" only:
  there the sizing factors are fixed (k1 = k2 = 1), so m0 depends on the optimum only through the payload,
  m0(s) = m_fixed + sum_{k=1,2} (1 + r_k) s mp_ref_k + P(s), and
  dG/ds = (dP/ds m0 - P dm0/ds) / m0^2 with dm0/ds = sum_{k=1,2} (1 + r_k) mp_ref_k + dP/ds.
  (In scenarios 1 and 2 the optimal split k*(s) also enters m0, since r1 != r2, and dk*/ds would need the
  derivative of the optimum itself.)
- "payload_per_propellant", payload*(s) / (s (mp_ref1 + mp_ref2)), any scenario (mp1 + mp2 = s (mp_ref1 +
  mp_ref2) in scenario 2 by Eq. 28, and in the nominal scenario by definition): the payload bought per kg of
  solid propellant, dG/ds = (dP/ds s - P) / (s^2 (mp_ref1 + mp_ref2)).
"""

from __future__ import annotations

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax

from .._differentiate import solve_transcribed
from ..nlp import ESGRA, Status, status_code
from ..sweeps import compile_case
from ..transcription import transcribe
from ._vehicle_values import SCALE_NAME, VehicleValues, find_vehicle
from .vehicle_data import VehicleData
from .vlm1 import SWEEP_SEGMENTS, vlm1_problem, vlm1_solver, vlm1_transcription
from .vlm1_sweep import vlm1_family


@dataclasses.dataclass(frozen=True)
class DesignResult:
    """The outcome of `optimize_propellant_scale`.

    Attributes:
        scale: the final design variable s.
        merit: G at the final s; payload_kg, liftoff_kg: payload* and m0 there.
        converged: whether the last inner solve converged.
        history: per iteration, arrays "scale", "merit", "gradient", "payload_kg", "status".
    """

    scale: float
    merit: float
    payload_kg: float
    liftoff_kg: float
    converged: bool
    history: dict[str, np.ndarray]


OBJECTIVES = ("payload_fraction", "payload_per_propellant")


@dataclasses.dataclass(frozen=True)
class _Case:
    z: object
    success: object
    status: object
    outputs: dict
    dpayload: float  # d payload*/d mp12_scale [kg]


def merit_and_gradient(result, base: VehicleValues, scale: float, objective: str = "payload_fraction"):
    """(G, dG/ds) of one solved case of `VLM1Family` (its outputs and d payload*/d mp12_scale), see the
    module docstring."""
    P = float(result.outputs["payload_kg"])
    dP = float(result.dpayload)
    mp_ref = np.asarray(base.mp_ref)
    if objective == "payload_per_propellant":
        M = float(mp_ref[0] + mp_ref[1])
        return P / (scale * M), (dP * scale - P) / (scale**2 * M)
    m0 = float(result.outputs["liftoff_kg"])
    r = np.asarray(base.r)
    dm0 = float(np.sum((1.0 + r[:2]) * mp_ref[:2])) + dP
    return P / m0, (dP * m0 - P * dm0) / m0**2


def optimize_propellant_scale(
    s0: float = 1.0,
    steps: int = 25,
    learning_rate: float = 0.05,
    optimizer: optax.GradientTransformation | None = None,
    scenario: str = "nominal",
    objective: str = "payload_fraction",
    transcription: str = "collocation",
    segments: int = SWEEP_SEGMENTS,
    data: VehicleData | None = None,
    solver: ESGRA | None = None,
    bounds: tuple[float, float] = (0.3, 2.0),
    z0=None,
) -> DesignResult:
    """Maximise a figure of merit over the stage-1+2 propellant scale with an optax loop.

    Arguments:
        s0: initial scale (1 = the VLM-1 as built).
        steps: optimizer steps (each one a warm-started solve).
        learning_rate: of the default optimizer, adam with a cosine decay to 5 % over `steps`.
        optimizer: any optax transformation minimising -G (overrides `learning_rate`).
        scenario: "nominal", "1" or "2" ("payload_fraction" needs "nominal").
        objective: "payload_fraction" or "payload_per_propellant" (see the module docstring).
        transcription, segments, data, solver: as in `sweep_vlm1`.
        bounds: s is clipped into these after every step.
        z0: decision vector to start the first solve from (default the problem's guess).

    Returns:
        DesignResult with the per-iteration history.

    Raises:
        ValueError: for an unknown objective, "payload_fraction" outside the nominal scenario, or steps
            below 1.
    """
    if objective not in OBJECTIVES:
        raise ValueError(f"optimize_propellant_scale(objective={objective!r}): use one of {OBJECTIVES}.")
    if objective == "payload_fraction" and scenario != "nominal":
        raise ValueError(
            f"optimize_propellant_scale(scenario={scenario!r}): only 'nominal' has an exact "
            "envelope-theorem gradient of the payload fraction (in scenarios 1 and 2 the optimal split "
            "enters the lift-off mass); use objective='payload_per_propellant' there."
        )
    if not isinstance(steps, int) or steps < 1:
        raise ValueError(f"optimize_propellant_scale(steps={steps!r}) must be a positive integer.")
    solver = vlm1_solver() if solver is None else solver
    family = vlm1_family(scenario, transcription, segments, data)
    tp = family.base()
    base = VehicleValues.of(find_vehicle(tp))
    if optimizer is None:
        schedule = optax.cosine_decay_schedule(learning_rate, steps, alpha=0.05)
        optimizer = optax.adam(schedule)
    s = jnp.asarray(float(s0))
    state = optimizer.init(s)
    z = tp.guess() if z0 is None else jnp.asarray(z0, dtype=float)
    history = {k: [] for k in ("scale", "merit", "gradient", "payload_kg", "status")}
    result = None
    run = None
    for _ in range(steps + 1):
        row = family.row({SCALE_NAME: float(s)})
        if run is None:
            run, _ = compile_case(family, row, z, solver)
        case = run(row, z)
        dpayload = family.payload_derivatives(case.sensitivities)[family.names().index(SCALE_NAME)]
        result = _Case(case.z, case.success, case.status, case.outputs, float(dpayload))
        if bool(result.success):
            z = result.z  # warm start the next design from this optimum; a failed one is not reused
        G, dG = merit_and_gradient(result, base, float(s), objective)
        for k, v in (
            ("scale", float(s)),
            ("merit", G),
            ("gradient", dG),
            ("payload_kg", float(result.outputs["payload_kg"])),
            ("status", int(result.status)),
        ):
            history[k].append(v)
        if len(history["scale"]) > steps:
            break
        updates, state = optimizer.update(jnp.asarray(-dG), state, s)
        s = jnp.clip(optax.apply_updates(s, updates), *bounds)
    return DesignResult(
        scale=history["scale"][-1],
        merit=history["merit"][-1],
        payload_kg=history["payload_kg"][-1],
        liftoff_kg=float(result.outputs["liftoff_kg"]),
        converged=bool(result.status == status_code(Status.converged)),
        history={k: np.asarray(v) for k, v in history.items()},
    )


@dataclasses.dataclass(frozen=True)
class Stage2Design:
    """The outcome of `optimize_stage2_propellant`.

    Attributes:
        k2: the stage-2 propellant factor of the last converged step (mp2 = k2 mp2_ref).
        payload_kg: the optimal payload there; gradient: d payload*/d k2 there [kg].
        converged: whether the loop's last solve converged (False: it stopped at a solve that failed).
        history: per iteration, arrays "k2", "payload_kg", "gradient", "status" (the solve's status code).
    """

    k2: float
    payload_kg: float
    gradient: float
    converged: bool
    history: dict[str, np.ndarray]


@eqx.filter_jit
def _payload_and_gradient(tp, index: int, k2, z0, solver):
    """(payload*, d payload*/d k2) of the transcribed problem with parameter `index` (k2) set to k2, by
    jax.value_and_grad through the solve, and the optimum's z and status."""

    def payload(k2):
        problem = eqx.tree_at(lambda t: t.problem.parameters[index].value, tp, k2)
        opt = solve_transcribed(problem, z0, solver)
        return find_vehicle(problem).payload_mass(opt.trajectory.p["kc"]), (opt.z, opt.result.code)

    (value, (z, code)), grad = jax.value_and_grad(payload, has_aux=True)(k2)
    return value, grad, z, code


def optimize_stage2_propellant(
    k0: float = 1.0,
    steps: int = 30,
    learning_rate: float = 0.05,
    optimizer: optax.GradientTransformation | None = None,
    gradient_tol: float = 0.5,
    transcription: str = "collocation",
    segments: int = SWEEP_SEGMENTS,
    data: VehicleData | None = None,
    solver: ESGRA | None = None,
    bounds: tuple[float, float] = (0.5, 1.5),
    z0=None,
) -> Stage2Design:
    """Maximise the optimal payload of the nominal VLM-1 over its stage-2 propellant factor k2, by optax
    steps along `jax.grad` of the payload through the solve.

    Each step solves the nominal problem (k1 = 1, k2 fixed at the current value) from the previous step's
    optimum and differentiates its payload with respect to k2 by the implicit adjoint. The maximiser is
    scenario 1's k2 (k2 free in the NLP), up to the loop's own convergence. A step whose solve fails
    (from the previous optimum, then from the problem's guess) is halved back toward the last converged
    design, up to three times; a failed solve has no derivative, so the loop stops at one it cannot
    recover and says so (`converged`).

    Arguments:
        k0: the initial k2.
        steps: the most optimizer steps (each one a warm-started solve and its derivative).
        learning_rate: of the default optimizer, adam without momentum (`b1 = 0`): the payload is a smooth
            deterministic function of k2, and momentum carries the steps past its maximum.
        optimizer: any optax transformation minimising -payload (overrides `learning_rate`).
        gradient_tol: the loop stops once |d payload*/d k2| <= this [kg].
        transcription, segments, data: the nominal problem's transcription, mesh and vehicle data.
        solver: default `vlm1_solver()`.
        bounds: k2 is clipped into these after every step (within the parameter's bounds 0.2-2).
        z0: decision vector of the first solve (default the problem's forward-simulated guess).

    Returns:
        Stage2Design: the last converged design and the per-iteration history.

    Raises:
        ValueError: for steps below 1, a gradient_tol that is not positive, or bounds outside (0.2, 2) or
            not increasing.
    """
    if not isinstance(steps, int) or steps < 1:
        raise ValueError(f"optimize_stage2_propellant(steps={steps!r}) must be a positive integer.")
    if not gradient_tol > 0:
        raise ValueError(f"optimize_stage2_propellant(gradient_tol={gradient_tol!r}) must be positive.")
    lo, hi = (float(b) for b in bounds)
    if not (0.2 <= lo < hi <= 2.0):
        raise ValueError(
            f"optimize_stage2_propellant(bounds={bounds!r}) must be increasing and within the k2 parameter's "
            "bounds (0.2, 2.0)."
        )
    solver = vlm1_solver() if solver is None else solver
    tp = transcribe(vlm1_problem("nominal", data), vlm1_transcription(transcription, segments))
    index = [par.name for par in tp.problem.parameters].index("k2")
    optimizer = optax.adam(learning_rate, b1=0.0) if optimizer is None else optimizer
    ok = status_code(Status.converged)
    guess = tp.guess()

    def evaluate(k2, start):
        out = _payload_and_gradient(tp, index, k2, start, solver)
        if int(out[3]) != ok:  # from the previous optimum the new k2 may be too far: from the guess
            out = _payload_and_gradient(tp, index, k2, guess, solver)
        return out

    # float64, not weakly typed, like the optimizer's updates: one compiled program for every step.
    k2 = jnp.clip(jnp.array(float(k0), dtype=jnp.float64), lo, hi)
    state = optimizer.init(k2)
    z = guess if z0 is None else jnp.asarray(z0, dtype=float)
    history = {key: [] for key in ("k2", "payload_kg", "gradient", "status")}
    last = None  # (k2, payload, gradient) of the last converged step
    for _ in range(steps + 1):
        payload, grad, z_opt, code = evaluate(k2, z)
        for _ in range(3 if last is not None else 0):
            if int(code) == ok:
                break
            k2 = 0.5 * (k2 + last[0])
            payload, grad, z_opt, code = evaluate(k2, z)
        for key, v in (("k2", k2), ("payload_kg", payload), ("gradient", grad), ("status", code)):
            history[key].append(float(v) if key != "status" else int(v))
        if int(code) != ok:
            break
        last, z = (k2, float(payload), float(grad)), z_opt  # the next step starts from this optimum
        if abs(float(grad)) <= gradient_tol or len(history["k2"]) > steps:
            break
        updates, state = optimizer.update(-grad, state, k2)
        k2 = jnp.clip(optax.apply_updates(k2, updates), lo, hi)
    if last is None:
        last = (k2, float("nan"), float("nan"))
    return Stage2Design(
        k2=float(last[0]),
        payload_kg=last[1],
        gradient=last[2],
        converged=history["status"][-1] == ok,
        history={key: np.asarray(v) for key, v in history.items()},
    )


def sweep_optimum(scales: np.ndarray, fraction: np.ndarray, converged: np.ndarray) -> float:
    """The maximiser of a figure-of-merit curve sampled on a sweep: a parabola through the best converged
    point and its two neighbours (the best point itself at an end of the grid)."""
    f = np.where(converged, fraction, -np.inf)
    i = int(np.argmax(f))
    if i == 0 or i == len(f) - 1 or not (converged[i - 1] and converged[i + 1]):
        return float(scales[i])
    x, y = scales[i - 1 : i + 2], f[i - 1 : i + 2]
    a, b, _ = np.polyfit(x, y, 2)
    return float(-b / (2 * a)) if a < 0 else float(scales[i])
