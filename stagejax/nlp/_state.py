"""The private state of ESGRA: the loop carry of the gradient cycles and what a cycle derives from it."""

from collections.abc import Callable

import equinox as eqx
from jaxtyping import Array, PyTree

from ._gram_solver import GramFactor
from ._jacobian import BlockJacobian
from ._solution import History, Status

__all__ = ["Attempts", "Cycle", "GradientPhase", "State"]


class GradientPhase(eqx.Module):
    """Gradient-phase quantities at a feasible point."""

    # linearisation at the point and the active set
    jac: Array | BlockJacobian
    factor: GramFactor
    free: Array
    # multipliers and optimality
    lam: Array
    residual: Array  # grad f + A^T lambda on every variable (bound multipliers on held ones)
    Q: Array
    released: Array
    # search direction: the step is -alpha * direction
    direction: Array
    slope: Array  # dF/dalpha at alpha = 0 (negative for a descent direction)
    point: Array  # z where this gradient phase was evaluated
    objective_gradient: Array  # grad f there
    memory: PyTree  # the search direction's own memory (`AbstractDirection.init`)
    newton: Array  # the direction is quasi-Newton scaled (first trial step alpha = 1)
    # fallback: this cycle retries, along the projected gradient, a direction that failed; its first
    # trial step is fallback_step (`AbstractDirection.fallback_step`; 0: the first-cycle rule)
    fallback: Array
    fallback_step: Array


class State(eqx.Module):
    """State of the ESGRA loop, carried from one gradient cycle to the next."""

    # current feasible point
    z: Array
    f: Array
    g: Array
    P: Array
    # gradient phase at z
    gradient: GradientPhase
    # step-size memory
    alpha: Array
    initial: Array  # the next cycle is the first restoration (from the guess)
    # counters
    cycle: Array
    restoration_steps: Array
    jacobian_evaluations: Array
    fallbacks: Array
    # outcome
    step: Array  # the last step tried (the accepted one, or the smallest of a failed cycle)
    step_limit: Array  # the largest step that the bounds allowed along that cycle's direction
    done: Array
    status: Status
    history: History


class Attempts(eqx.Module):
    """The trial steps of a gradient cycle so far: the step rule's probes, then restorations."""

    # progress
    tries: Array
    alpha: Array  # the step size of the next trial
    accepted: Array
    restored: Array  # the last restoration succeeded
    restored_any: Array  # some trial's restoration (probes aside) succeeded: its F did not decrease
    # where the last restoration ended, with its linearisation
    z: Array
    g: Array
    P: Array
    jac: Array | BlockJacobian | None
    factor: GramFactor | None
    # counters
    steps: Array
    jacobian_evaluations: Array


class Cycle(eqx.Module):
    """What a gradient cycle derives from its start (a pure function of the state; recomputed freely)."""

    alpha0: Array
    t_max: Array
    move: Callable = eqx.field(static=True)
    F_old: Array
    probes: Array
    max_steps: Array
    max_tries: Array
    stall_ratio: Array
