"""A decision vector from a trajectory given in physical units (a guess that is not a forward simulation).

Each phase is given by samples: times t (k,), states x (k, n) and, optionally, controls u (k, m). They are
interpolated linearly in normalised phase time onto the transcription's state points and, for `Free`
laws, onto its control nodes. A previous solution's `Trajectory` is such a sample (mesh refinement: solve
on a coarse mesh, then start the fine one from it), and so is a hand-made straight line between the
boundary conditions.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np


def _field(sample, name):
    if isinstance(sample, Mapping):
        return sample.get(name)
    return getattr(sample, name, None)


def _interp(taus_new, taus, values):
    values = np.asarray(values, dtype=float)
    return np.stack([np.interp(taus_new, taus, values[:, c]) for c in range(values.shape[1])], axis=1)


def guess_from_samples(tp, phases: Sequence, p: dict | None = None, law_params=None):
    """The decision vector of a trajectory sampled in physical units.

    Arguments:
        tp: the TranscribedProblem.
        phases: one sample per phase: a mapping or object with `t` (k,) increasing times [s], `x` (k, n)
            states and optionally `u` (k, m) controls (a `Trajectory`'s `.phases` qualify). The free
            durations are t[-1] - t[0]; the fixed ones are the problem's.
        p: the parameter values (physical units); default the problem's guesses (or the trajectory's
            `p` when `phases` is a Trajectory).
        law_params: per phase, per channel, the parameters of the laws that are not `Free` (physical
            units); default the laws' own guesses (or the Trajectory's when their sizes agree).

    Returns:
        The decision vector z (non-dimensional), for `solve(..., guess=z)`.

    Raises:
        ValueError: on a wrong number of phases, a sample of the wrong shape or times that do not
            increase.
    """
    prob, lay = tp.problem, tp.layout
    n, m = prob.num_states, prob.num_controls
    source_law_params = None
    if hasattr(phases, "phases") and hasattr(phases, "law_params"):
        p = dict(phases.p) if p is None else p
        source_law_params = phases.law_params
        phases = phases.phases
    if len(phases) != len(prob.phases):
        raise ValueError(
            f"guess_from_samples needs one sample per phase ({len(prob.phases)}); got {len(phases)}."
        )
    p = prob.parameter_values() if p is None else p
    p = {par.name: np.asarray(p.get(par.name, par.value), dtype=float) for par in prob.parameters}
    durations = np.array([float(ph.duration) for ph in prob.phases])
    states, laws = [], []
    for i, (ph, sample) in enumerate(zip(prob.phases, phases, strict=True)):
        t = np.asarray(_field(sample, "t"), dtype=float)
        x = np.asarray(_field(sample, "x"), dtype=float)
        u = _field(sample, "u")
        if t.ndim != 1 or t.shape[0] < 2 or np.any(np.diff(t) <= 0):
            raise ValueError(f"phase '{ph.name}': the sample's t must be (k,) increasing times with k >= 2.")
        if x.shape != (t.shape[0], n):
            raise ValueError(
                f"phase '{ph.name}': the sample's x has shape {x.shape}; expected {(t.shape[0], n)}."
            )
        if u is not None and np.shape(u) != (t.shape[0], m):
            raise ValueError(
                f"phase '{ph.name}': the sample's u has shape {np.shape(u)}; expected {(t.shape[0], m)}."
            )
        if ph.free_duration:
            durations[i] = t[-1] - t[0]
        tau = (t - t[0]) / (t[-1] - t[0])
        s = lay.segments[i]
        states.append(_interp(np.asarray(tp.method.point_taus(s)), tau, x))
        per = []
        for c, law in enumerate(ph.controls):
            k = lay.laws[i][c][1]
            if law.nodal and u is not None:
                grid = np.linspace(0.0, 1.0, k)
                per.append(np.interp(grid, tau, np.asarray(u, dtype=float)[:, c]))
            elif law_params is not None:
                per.append(np.asarray(law_params[i][c], dtype=float))
            elif source_law_params is not None and np.size(source_law_params[i][c]) == k:
                per.append(np.asarray(source_law_params[i][c], dtype=float))
            else:
                per.append(law.initial_params(s + 1))
        laws.append(per)
    return tp.encode(durations, p, laws, states)
