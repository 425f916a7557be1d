"""Parametric control laws of one control channel within one phase (paper Table 1 and Eq. 19).

A law maps its parameters, the normalised phase time tau in [0, 1], the time, the state and the static
parameters to the control value. Laws with parameters contribute them to the decision vector; the
gravity turn has none (its value is a function of the state).

A law also says which of its parameters its values over a span of the phase read (`columns`) and whether
they are values on a grid over the phase (`nodal`): the transcription builds the Jacobian's sparsity and
the Gram structure's global columns from these, and bounds nodal values by the phase's control bounds.
"""

from __future__ import annotations

import abc
import dataclasses
import math
from collections.abc import Callable
from typing import ClassVar

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jax import Array
from jax.typing import ArrayLike


class AbstractControlLaw(eqx.Module):
    """A control law of one channel; concrete laws say how many parameters they have on a mesh.

    Class attributes:
        nodal: True when the parameters are the control's values on a grid over the phase (each read
            only near its time, bounded by the phase's `control_bounds` directly); False when every
            parameter shapes the whole phase (its columns are global to the phase, and control bounds
            become path inequalities).
    """

    nodal: eqx.AbstractClassVar[bool]

    @abc.abstractmethod
    def num_params(self, nodes: int) -> int:
        """Number of decision parameters of the law on a phase mesh with `nodes` control nodes."""

    @abc.abstractmethod
    def initial_params(self, nodes: int) -> np.ndarray:
        """Initial guess of the parameters (NumPy, physical units)."""

    @abc.abstractmethod
    def param_bounds(self, nodes: int) -> tuple[np.ndarray, np.ndarray]:
        """Lower and upper bounds of the parameters."""

    @abc.abstractmethod
    def columns(self, nodes: int, start: float, end: float) -> np.ndarray:
        """The parameters that the control's values at normalised times in [start, end] depend on.

        Arguments:
            nodes: number of control nodes of the phase mesh (segments + 1).
            start, end: normalised phase times, 0 <= start <= end <= 1 (equal for a single point).

        Returns:
            Increasing indices into the law's parameters (NumPy integers).
        """

    @abc.abstractmethod
    def value(self, params: Array, tau: ArrayLike, t: ArrayLike, x: Array, p: dict) -> Array:
        """Control value at normalised phase time tau (0 at the phase start, 1 at its end)."""

    def with_start(self, params: np.ndarray, value: float) -> np.ndarray:
        """Parameters changed so that the law starts at `value` (used to make a guess continuous)."""
        return params

    def for_value(self) -> AbstractControlLaw:
        """The law as `value` sees it: the fields that only the host reads (guesses, bounds) at fixed values.

        Channels whose laws agree in this form share one traced evaluation (`problem._controls`). The
        default, the law itself, is always correct; a law overrides it to let channels that differ only
        in their guesses or bounds share.
        """
        return self

    def with_end(self, params: np.ndarray, value: float) -> np.ndarray:
        """Parameters changed so that the law ends at `value` (used to make a guess continuous)."""
        return params


def _host_fields_fixed(law: AbstractControlLaw, cls: type, **fixed) -> AbstractControlLaw:
    # A built-in law with its host-only fields at fixed values; a subclass, whose own `value` may read
    # them, is left as it is.
    return dataclasses.replace(law, **fixed) if type(law) is cls else law


def _every_parameter(law: AbstractControlLaw, nodes: int) -> np.ndarray:
    # A law whose parameters shape the whole phase reads all of them at every time.
    return np.arange(law.num_params(nodes))


class Constant(AbstractControlLaw):
    """A constant control value, one parameter.

    Arguments:
        guess: initial value (e.g. radians for an attitude angle).
        lower, upper: bounds of the value.
    """

    nodal: ClassVar[bool] = False
    guess: float
    lower: float = -math.inf
    upper: float = math.inf

    def num_params(self, nodes):
        return 1

    def initial_params(self, nodes):
        return np.array([self.guess], dtype=float)

    def param_bounds(self, nodes):
        return np.array([self.lower], dtype=float), np.array([self.upper], dtype=float)

    def columns(self, nodes, start, end):
        return _every_parameter(self, nodes)

    def value(self, params, tau, t, x, p):
        return params[0] + 0.0 * jnp.asarray(tau)

    def for_value(self):
        return _host_fields_fixed(self, Constant, guess=0.0, lower=-math.inf, upper=math.inf)

    def with_start(self, params, value):
        return np.array([value], dtype=float)

    def with_end(self, params, value):
        return np.array([value], dtype=float)


class Linear(AbstractControlLaw):
    """A control that varies linearly in time from a start value to an end value, two parameters.

    Arguments:
        start, end: initial guesses of the values at the phase start and end.
        lower, upper: bounds of both values.
    """

    nodal: ClassVar[bool] = False
    start: float
    end: float
    lower: float = -math.inf
    upper: float = math.inf

    def num_params(self, nodes):
        return 2

    def initial_params(self, nodes):
        return np.array([self.start, self.end], dtype=float)

    def param_bounds(self, nodes):
        return np.full(2, self.lower, dtype=float), np.full(2, self.upper, dtype=float)

    def columns(self, nodes, start, end):
        return _every_parameter(self, nodes)

    def value(self, params, tau, t, x, p):
        return params[0] + (params[1] - params[0]) * tau

    def for_value(self):
        return _host_fields_fixed(self, Linear, start=0.0, end=0.0, lower=-math.inf, upper=math.inf)

    def with_start(self, params, value):
        return np.array([value, params[1]], dtype=float)

    def with_end(self, params, value):
        return np.array([params[0], value], dtype=float)


class GravityTurn(AbstractControlLaw):
    """Zero angle of attack: the control equals the flight-path angle of a velocity, no parameter.

    Arguments:
        angle: `angle(t, x, p)`, the angle to follow (for an ascent, the pitch of the air-relative
            velocity). Use an `eqx.Module` or `eqx.Partial` so that its data are traced, not baked in.
    """

    nodal: ClassVar[bool] = False
    angle: Callable | None = None

    def num_params(self, nodes):
        return 0

    def initial_params(self, nodes):
        return np.zeros(0)

    def param_bounds(self, nodes):
        return np.zeros(0), np.zeros(0)

    def columns(self, nodes, start, end):
        return _every_parameter(self, nodes)

    def value(self, params, tau, t, x, p):
        return self.angle(t, x, p)


class Free(AbstractControlLaw):
    """A free control: its values at the mesh nodes are decision variables, piecewise linear in time.

    Arguments:
        guess: initial value at every node, or a function of tau in [0, 1] giving it.
        lower, upper: bounds of the node values.
        midpoints: also a value at the midpoint of every segment (2 s + 1 values on s segments,
            piecewise linear between them). Hermite-Simpson then has an independent control at each
            collocation midpoint, as in Betts (2010, Sec. 4.6.6), which a nonconvex path equality there
            (|u| = 1) needs: the mean of two unit vectors is not one.
    """

    nodal: ClassVar[bool] = True
    guess: float | Callable = 0.0
    lower: float = -math.inf
    upper: float = math.inf
    midpoints: bool = eqx.field(static=True, default=False)

    def num_params(self, nodes):
        return 2 * nodes - 1 if self.midpoints else nodes

    def initial_params(self, nodes):
        tau = np.linspace(0.0, 1.0, self.num_params(nodes))
        if callable(self.guess):
            return np.asarray([float(self.guess(s)) for s in tau], dtype=float)
        return np.full(tau.shape[0], float(self.guess))

    def param_bounds(self, nodes):
        k = self.num_params(nodes)
        return np.full(k, self.lower, dtype=float), np.full(k, self.upper, dtype=float)

    def columns(self, nodes, start, end):
        # Piecewise linear on a uniform grid: a value at grid coordinate g reads the grid values around
        # g, only the one value when g is a grid point (within round-off of the normalised times).
        last = self.num_params(nodes) - 1
        lo = max(0, math.floor(start * last + 1e-9))
        hi = min(last, math.ceil(end * last - 1e-9))
        return np.arange(lo, hi + 1)

    def value(self, params, tau, t, x, p):
        grid = jnp.linspace(0.0, 1.0, params.shape[0])
        return jnp.interp(tau, grid, params)

    def for_value(self):
        return _host_fields_fixed(self, Free, guess=0.0, lower=-math.inf, upper=math.inf)

    def with_start(self, params, value):
        out = np.array(params, dtype=float)
        out[0] = value
        return out

    def with_end(self, params, value):
        out = np.array(params, dtype=float)
        out[-1] = value
        return out
