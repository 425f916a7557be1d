"""The Jacobian's sparsity: row patterns from the index maps, column colouring, the Gram structure's band.

A segment's defect rows depend only on the state points of that segment (`segment_points`), the law
parameters that the controls over the segment read (`AbstractControlLaw.columns`: every parameter of a
law that shapes the whole phase, the values of a nodal law around the segment), the durations and the
static parameters. A path point's rows depend likewise on the state points that give the state there and
the law parameters read at its time. From these patterns (index bookkeeping on the Grid, not probing) the
columns are coloured greedily so that no two columns of one colour share a row; the local rows' Jacobian
is then K forward-mode products (K = number of colours, about 2n plus the few global columns, instead of
all ~ P (N + 1) n columns), gathered back into a dense array. Inside those products a large dynamics or
path function is differentiated through its own Jacobian in its few point inputs (1 + n + m + the static
parameters, fewer than K), applied to the K tangents (stagejax/problem/_pointwise.py). Boundary rows
(continuity, boundary conditions, the problem's equalities and inequalities) depend only on the first and
last state point of each phase and the law parameters read at the phase ends: their Jacobian is forward
mode over that short list of columns alone.

The Gram structure (stagejax/nlp/_gram.py) takes the rows local to the mesh in mesh order: per segment,
its defect rows, then the path equality and the path inequality rows of the path points assigned to it
(`PathPoints.segment`), then after each phase the state continuity rows of its junction with the next
(reading one state of the phase's last point and of the next phase's first point, or with a link every
state of the last point). The global columns it holds out are the durations, the parameters and the
parameters of the laws that are not nodal.
"""

from __future__ import annotations

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from ..nlp._gram import GramStructure, gram_structure
from ..problem._problem import Problem
from ._grid import Grid


class ColoredJacobian(eqx.Module):
    """Seeds and sparsity pattern of a column-coloured sparse Jacobian."""

    seeds: Array  # (K, n) one row per colour
    color_of_col: Array  # (n,) colour of each column
    pattern: Array  # (num_rows, n) bool: the structurally nonzero entries
    num_rows: int = eqx.field(static=True)

    @property
    def num_colors(self) -> int:
        return self.seeds.shape[0]

    def __call__(self, fun, z: Array) -> Array:
        """Dense Jacobian of `fun` at z from K forward-mode products.

        Entry (i, j) is row i of the product for column j's colour, kept where the pattern has a
        nonzero: a gather with a fixed index per column (vectorises, also under vmap, unlike a scatter of
        the nonzeros).
        """
        compressed = self.compressed(fun, z)
        return jnp.where(self.pattern, jnp.take(compressed.T, self.color_of_col, axis=1), 0.0)

    def compressed(self, fun, z: Array) -> Array:
        """(K, num_rows) the K forward-mode products, one per colour."""
        _, lin = jax.linearize(fun, z)
        return jax.vmap(lin)(self.seeds)

    def entries(self, compressed: Array, r, c) -> Array:
        """Entries (r, c) of the Jacobian from its `compressed` products (index arrays that broadcast,
        in range), without the dense array."""
        return jnp.where(self.pattern[r, c], compressed[self.color_of_col[c], r], 0.0)


def color_pattern(row_cols: list[np.ndarray], n: int) -> ColoredJacobian:
    """Greedy column colouring (largest degree first) of a sparsity pattern given row by row.

    Arguments:
        row_cols: per row, the columns it depends on.
        n: number of columns.

    Returns:
        The ColoredJacobian.
    """
    col_rows: list[list[int]] = [[] for _ in range(n)]
    for r, cols in enumerate(row_cols):
        for c in cols:
            col_rows[c].append(r)
    color = -np.ones(n, dtype=int)
    row_colors: list[set[int]] = [set() for _ in row_cols]
    for j in sorted(range(n), key=lambda j: -len(col_rows[j])):
        forbidden = set().union(*(row_colors[r] for r in col_rows[j])) if col_rows[j] else set()
        c = 0
        while c in forbidden:
            c += 1
        color[j] = c
        for r in col_rows[j]:
            row_colors[r].add(c)
    k = int(color.max()) + 1 if n else 0
    seeds = np.zeros((k, n))
    seeds[color, np.arange(n)] = 1.0
    rows = np.concatenate([np.full(len(c), r) for r, c in enumerate(row_cols)] + [np.zeros(0, int)])
    cols = np.concatenate([np.asarray(c, dtype=int) for c in row_cols] + [np.zeros(0, int)])
    pattern = np.zeros((len(row_cols), n), bool)
    pattern[rows, cols] = True
    return ColoredJacobian(
        jnp.asarray(seeds),
        jnp.asarray(np.asarray(color, dtype=np.int32)),
        jnp.asarray(pattern),
        len(row_cols),
    )


def law_columns(problem: Problem, grid: Grid, i: int, start: float, end: float) -> list[int]:
    """Columns of z that phase i's controls at normalised times in [start, end] read (all channels).

    Raises:
        ValueError: when a law's `columns` gives an index outside its parameters.
    """
    lay = grid.layout
    out = []
    for c, (law, (s0, k)) in enumerate(zip(problem.phases[i].controls, lay.laws[i], strict=True)):
        cols = np.asarray(law.columns(lay.segments[i] + 1, start, end), dtype=int)
        if np.any((cols < 0) | (cols >= k)):
            raise ValueError(
                f"phase '{problem.phases[i].name}', control {c}: {type(law).__name__}.columns(nodes, start, "
                f"end) gave {cols.tolist()}, outside the law's {k} parameters; it must return indices "
                f"0 ... {k - 1} into its parameters."
            )
        out += [s0 + int(j) for j in cols]
    return out


def phase_global_columns(problem: Problem, grid: Grid, i: int) -> list[int]:
    """Columns of phase i's laws that are not nodal (every parameter shapes the whole phase)."""
    per = zip(problem.phases[i].controls, grid.layout.laws[i], strict=True)
    return [c for law, (s0, k) in per if not law.nodal for c in range(s0, s0 + k)]


def _row(cols: list[int]) -> np.ndarray:
    return np.unique(np.asarray(cols, dtype=int))


@dataclasses.dataclass(frozen=True)
class RowPatterns:
    """Column patterns of the rows local to the mesh, and the columns of the boundary rows.

    Fields (NumPy):
        defects: per defect row, its columns (row order of `eq`).
        path_eq, path_ineq: per path equality (inequality) row, its columns, in row order.
        path_eq_segment, path_ineq_segment: per path row, the segment whose Gram block it joins.
        boundary: every column a boundary row may read (sorted).
    """

    defects: list[np.ndarray]
    path_eq: list[np.ndarray]
    path_ineq: list[np.ndarray]
    path_eq_segment: list[int]
    path_ineq_segment: list[int]
    boundary: np.ndarray


def row_patterns(problem: Problem, method, grid: Grid) -> RowPatterns:
    """The column patterns of a transcription's rows (see the module docstring).

    Arguments:
        problem: the optimal control problem.
        method: the transcription.
        grid: its index maps (`transcription._grid.grid`).

    Returns:
        The RowPatterns.
    """
    lay, glob = grid.layout, grid.layout.global_cols()
    defects = []
    for i, s in enumerate(lay.segments):
        for k in range(s):
            cols = glob + law_columns(problem, grid, i, k / s, (k + 1) / s)
            for j in method.segment_points(s, k):
                cols += lay.point_cols(i, j)
            defects += [_row(cols)] * grid.rows_per_segment
    path_eq, path_ineq, eq_segment, ineq_segment = [], [], [], []
    for i, s in enumerate(lay.segments):
        k_eq, k_in = (0, 0) if grid.path is None else grid.path.sizes[i]
        if k_eq == 0 and k_in == 0:
            continue
        pts = method.path_points(s)
        since = pts.taus if pts.since is None else pts.since
        for q, tau in enumerate(pts.taus):
            cols = glob + law_columns(problem, grid, i, since[q], tau)
            for j in pts.state_points[q]:
                cols += lay.point_cols(i, j)
            row = _row(cols)
            path_eq += [row] * k_eq
            eq_segment += [pts.segment[q]] * k_eq
            path_ineq += [row] * k_in
            ineq_segment += [pts.segment[q]] * k_in
    boundary = list(glob)
    for i, npts in enumerate(lay.points):
        boundary += law_columns(problem, grid, i, 0.0, 0.0) + law_columns(problem, grid, i, 1.0, 1.0)
        boundary += lay.point_cols(i, 0) + lay.point_cols(i, npts - 1)
    return RowPatterns(defects, path_eq, path_ineq, eq_segment, ineq_segment, _row(boundary))


def _junction_rows(problem: Problem, grid: Grid, i: int) -> list[np.ndarray]:
    # The columns of the state continuity rows between phases i and i + 1, one row per state.
    lay = grid.layout
    last, first = lay.point_cols(i, lay.points[i] - 1), lay.point_cols(i + 1, 0)
    if problem.phases[i + 1].link is None:
        return [np.asarray(sorted((last[c], first[c])), dtype=int) for c in range(lay.n)]
    # A link's row c reads every state of the previous phase's last point.
    return [np.unique(np.asarray(last + [first[c]], dtype=int)) for c in range(lay.n)]


def band_structure(problem: Problem, grid: Grid, rows: RowPatterns) -> GramStructure | None:
    """The Gram structure of the transcribed NLP (band in mesh order, see the module docstring).

    Arguments:
        problem: the optimal control problem.
        grid: the index maps.
        rows: the row patterns (`row_patterns`).

    Returns:
        The GramStructure, or None when the rows are not block tridiagonal.
    """
    lay, rps, path = grid.layout, grid.rows_per_segment, grid.path
    P, N = len(problem.phases), lay.size
    band_cols, band_index, band_sizes = [], [], []
    eq_row, ineq_row = 0, 0  # the phase's first path row among the path equality (inequality) rows
    for i, s in enumerate(lay.segments):
        d0 = grid.defects[i][0]
        k_eq = 0 if path is None else path.sizes[i][0] * path.points[i]
        k_in = 0 if path is None else path.sizes[i][1] * path.points[i]
        for k in range(s):
            mine = [r for r in range(eq_row, eq_row + k_eq) if rows.path_eq_segment[r] == k]
            mine_in = [r for r in range(ineq_row, ineq_row + k_in) if rows.path_ineq_segment[r] == k]
            defect = list(range(d0 + k * rps, d0 + (k + 1) * rps))
            band_cols += [rows.defects[r] for r in defect] + [rows.path_eq[r] for r in mine]
            band_index += defect + [path.eq_start + r for r in mine]
            # A banded path inequality is row num_eq + its index in `ineq`, with its own slack column.
            for r in mine_in:
                band_cols.append(np.append(rows.path_ineq[r], N + path.ineq_start + r))
                band_index.append(grid.num_eq + path.ineq_start + r)
            band_sizes.append(rps + len(mine) + len(mine_in))
        eq_row += k_eq
        ineq_row += k_in
        if i < P - 1:
            band_cols += _junction_rows(problem, grid, i)
            start = grid.continuity[0] + i * lay.n
            band_index += list(range(start, start + lay.n))
            band_sizes.append(lay.n)
    banded_ineq = path is not None and path.num_ineq > 0
    return gram_structure(
        band_cols,
        band_sizes,
        grid.num_eq,
        N,
        np.asarray(
            lay.global_cols() + [c for i in range(P) for c in phase_global_columns(problem, grid, i)],
            dtype=int,
        ),
        row_index=np.asarray(band_index, dtype=int),
        # With path inequalities in the band, the structure is of the slack-augmented Jacobian.
        num_ineq=grid.num_ineq if banded_ineq else 0,
    )
