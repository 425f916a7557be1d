"""VLM-1 vehicle design: an optax loop over the propellant load using the envelope-theorem gradient.

Design variable: s = mp12_scale, the factor on the reference propellant of stages 1 and 2 together (both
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

import jax.numpy as jnp
import numpy as np
import optax

from ..nlp import ESGRA, Status, status_code
from ..sweeps import compile_case
from ._vehicle_values import SCALE_NAME, VehicleValues, find_vehicle
from .vehicle_data import VehicleData
from .vlm1 import SWEEP_SEGMENTS, vlm1_solver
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
