"""Problem families: transcribed problems that differ only in numbers, the thing a sweep runs over.

A family maps values of named parameters to a `TranscribedProblem` of one fixed structure (the same
pytree with other leaf values), so that one jitted, vmapped solve serves every case of a sweep and the
derivative of the optimum with respect to each name follows from the multipliers (`_sensitivity`).
`FunctionFamily` wraps a plain builder function; a scenario subclasses `AbstractFamily` to add its own
validation, output columns and figures (VLM-1: `stagejax.scenarios.vlm1_sweep.VLM1Family`).
"""

from __future__ import annotations

import abc
from collections.abc import Callable, Mapping

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jax import Array

from ..transcription import TranscribedProblem


class AbstractFamily(eqx.Module):
    """A family of transcribed problems indexed by named scalar parameters.

    A case is a full vector of values, one per name in `names()` order: the compiled solve of a family
    is the same whichever names a sweep varies, so a sweep over any of them, a single case and a design
    loop share its programs.
    """

    @abc.abstractmethod
    def nominal(self) -> dict[str, float]:
        """Every parameter name of the family with its nominal value (host floats), in a fixed order."""

    @abc.abstractmethod
    def build(self, values: Mapping[str, Array]) -> TranscribedProblem:
        """The problem at `values` (every name of `nominal`). Traceable in the values."""

    def names(self) -> tuple[str, ...]:
        """The parameter names, in the order of a case's value vector."""
        return tuple(self.nominal())

    def base(self) -> TranscribedProblem:
        """The problem at the nominal values (the warm start's problem)."""
        return self.build({n: jnp.asarray(v, dtype=float) for n, v in self.nominal().items()})

    def check(self, names: tuple[str, ...]) -> None:
        """Raise ValueError naming the first unknown parameter name and the known ones."""
        known = self.nominal()
        for name in names:
            if name not in known:
                raise ValueError(f"unknown sweep parameter {name!r}; this family has {sorted(known)}.")

    def row(self, values: Mapping[str, float] | None = None) -> np.ndarray:
        """The full value vector of a case: `values` for the names given, nominal for the rest.

        Raises:
            ValueError: for an unknown name.
        """
        values = {} if values is None else dict(values)
        self.check(tuple(values))
        return np.array([float(values.get(n, v)) for n, v in self.nominal().items()], dtype=float)

    def outputs(self, tp: TranscribedProblem, z: Array) -> dict[str, Array]:
        """Extra per-case columns at the returned point z (traceable; scalars)."""
        return {}

    def derived(self, names: tuple[str, ...], table: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
        """Extra columns computed from a finished sweep's table (host side; e.g. a rescaled derivative)."""
        return {}

    def figure_columns(self) -> dict[str, str]:
        """Columns drawn over 1-D and 2-D grids, column -> axis label."""
        return {"objective": "optimal objective f* [-]"}

    def axis_label(self, name: str) -> str:
        """The axis label of a parameter (its unit, when the family knows it)."""
        return name

    @property
    def label(self) -> str:
        """A short title for figures and messages."""
        return type(self).__name__


class FunctionFamily(AbstractFamily):
    """The family of a builder function `builder(values) -> TranscribedProblem`.

    Arguments:
        builder: called with a dict holding every name of `values` (traced arrays); it must return
            problems of one structure (change leaf values only, e.g. with `eqx.tree_at`).
        values: (name, nominal value) pairs.
        title: the family's label in figures.
    """

    builder: Callable[[dict], TranscribedProblem] = eqx.field(static=True)
    values: tuple[tuple[str, float], ...] = eqx.field(static=True)
    title: str = eqx.field(static=True, default="sweep")

    def __check_init__(self):
        if not callable(self.builder):
            raise ValueError(f"sweep(builder={self.builder!r}) must be a function of a dict of values.")
        if not self.values:
            raise ValueError("sweep(nominal=...) is empty; give every parameter's nominal value.")

    def nominal(self) -> dict[str, float]:
        return dict(self.values)

    def build(self, values: Mapping[str, Array]) -> TranscribedProblem:
        tp = self.builder(dict(values))
        if not isinstance(tp, TranscribedProblem):
            raise ValueError(
                f"the sweep builder returned {type(tp).__name__}; it must return a TranscribedProblem "
                "(stagejax.transcribe(problem, method))."
            )
        return tp

    @property
    def label(self) -> str:
        return self.title


def as_family(builder, nominal: Mapping[str, float] | None) -> AbstractFamily:
    """`builder` itself when it is a family; else a FunctionFamily of the function and `nominal`.

    Raises:
        ValueError: for a function without nominal values, or a family with them.
    """
    if isinstance(builder, AbstractFamily):
        if nominal is not None:
            raise ValueError("sweep(nominal=...) is for a builder function; a family knows its own values.")
        return builder
    if nominal is None:
        raise ValueError(
            "sweep(builder, grid, nominal={...}): a builder function needs the nominal value of every "
            "parameter it takes (the warm start's point and the padding of the last batch)."
        )
    return FunctionFamily(builder, tuple((str(k), float(v)) for k, v in nominal.items()))
