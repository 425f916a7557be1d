"""The Gram matrix A A^T of a block-sparse Jacobian, factorised by its structure instead of densely.

A transcribed optimal control problem has a Jacobian A (m x N) of a particular shape. Its defect rows and
the state continuity rows at the phase junctions, taken in mesh order and grouped into blocks of
consecutive segments, touch local columns (state points, free control nodes) shared only with the
neighbouring block, plus a few global columns (durations, static parameters, control-law parameters)
shared by many rows; its remaining rows (control continuity, boundary conditions, inequalities: the
border) are few. Split A by rows into these banded rows A_1 and the border rows A_2, and A_1 by columns
into its local part A_L and its global part G. Then

    M = A A^T + ridge I = [[M_11, M_12], [M_21, M_22]],   M_11 = B + G G^T,   B = A_L A_L^T + ridge I,

where B is block tridiagonal (nb blocks of b rows) and G has k << m columns. With B = L L^T (L lower
block bidiagonal, by one pass over the blocks) and

    Y_G = L^{-1} G,   Y_12 = L^{-1} M_12,   C = I + Y_G^T Y_G,   P = I - Y_G C^{-1} Y_G^T,

Woodbury's identity gives M_11^{-1} = L^{-T} P L^{-1}, and the Schur complement on the border is

    S = M_22 - M_21 M_11^{-1} M_12 = M_22 - Y_12^T P Y_12          (r_2 x r_2).

A solve M y = r is then q = L^{-1} r_1, y_2 = S^{-1} (r_2 - (P Y_12)^T q), y_1 = L^{-T} (P q - P Y_12 y_2):
one forward and one backward pass over the blocks. The factorisation computes L with Y_G and Y_12 in the
same pass (their forward substitution rides along), and factorises C and S by Cholesky (all symmetric
positive definite): about m b^2 + m k^2 + m r_2^2 operations against m^3 / 3 for the dense factor, and no
m x m array. On the VLM-1 Jacobians the solves are as accurate as the dense Cholesky's
(tests/test_gram.py).

`GramStructure` is what a transcription supplies (as `NLP.structure`); `gram_structure` builds it from
the row patterns and checks that the blocks really are tridiagonal, returning None (dense factorisation)
when they are not.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jax import lax
from jaxtyping import Array

from ._linalg import cho_solve, cholesky, solve_lower

__all__ = ["GramStructure", "StructuredFactor", "augment", "gram_structure", "structured_gram"]


class GramStructure(eqx.Module):
    """Row blocks and global columns of a Jacobian whose Gram matrix is block tridiagonal plus low rank.

    Fields (integer index arrays; their shapes fix the block sizes):
        banded_rows: (nb, b) rows of the banded part in block order; the value m (one past the last row)
            pads the last block.
        block_cols: (nb, w) the local columns that the rows of each block touch; the value N (one past
            the last column) pads.
        global_cols: (k,) columns shared across blocks (held out of the banded part).
        border_rows: (r_2,) the equality rows outside the banded part. The solver appends the
            inequality rows (and their slack columns) to the border.
        row_position: (m,) where each row sits in the banded rows (flattened, nb * b) followed by the
            border rows: a vector of values in that order is put back in row order by gathering
            `row_position`, with no scatter (XLA's CPU backend turns every scatter into a loop over its
            updates).
        col_source: (N, 2) for each column the (at most two) slots among the local columns of the blocks
            (flattened, nb * w) followed by the global columns that hold it, nb * w + k (a zero slot)
            where there is none: the column sums of a product by the blocks are two gathers.
        augmented: False: the structure covers the equality rows and the solver appends the inequality
            rows to the border (`augment`). True: it already describes the slack-augmented Jacobian
            (rows: equalities then inequalities; columns: variables then one slack per inequality),
            some inequality rows being in the band (path inequalities beside their segment).
    """

    banded_rows: Array
    block_cols: Array
    global_cols: Array
    border_rows: Array
    row_position: Array
    col_source: Array
    augmented: bool = eqx.field(static=True, default=False)

    def to_rows(self, banded: Array, border: Array) -> Array:
        """Values (nb * b, ...) of the banded rows and (r_2, ...) of the border rows in row order (m, ...)."""
        return _in_row_order(self.row_position, banded, border)

    def to_cols(self, local: Array, glob: Array) -> Array:
        """Column sums (N, ...) of contributions (nb * w, ...) on the blocks' local columns and (k, ...) on
        the global columns."""
        slots = jnp.concatenate([local, glob, jnp.zeros((1,) + local.shape[1:], local.dtype)])
        return slots[self.col_source[:, 0]] + slots[self.col_source[:, 1]]


def _in_row_order(row_position: Array, banded: Array, border: Array) -> Array:
    """`GramStructure.to_rows` given only its `row_position` (what a `StructuredFactor` keeps)."""
    return jnp.concatenate([banded, border])[row_position]


def _index_maps(
    rows: np.ndarray,
    block_cols: np.ndarray,
    global_cols: np.ndarray,
    border: np.ndarray,
    num_rows: int,
    num_cols: int,
) -> tuple[np.ndarray, np.ndarray]:
    """`GramStructure.row_position` and `GramStructure.col_source` of a structure (NumPy)."""
    order = np.concatenate([rows.ravel(), border])
    row_position = np.full(num_rows, -1, dtype=np.int64)
    real = order < num_rows
    row_position[order[real]] = np.flatnonzero(real)
    if np.any(row_position < 0):
        raise ValueError("GramStructure: every row must be a banded row or a border row.")
    nb, w = block_cols.shape
    zero = nb * w + len(global_cols)
    col_source = np.full((num_cols, 2), zero, dtype=np.int64)
    filled = np.zeros(num_cols, dtype=np.int64)
    for slot, c in enumerate(np.concatenate([block_cols.ravel(), global_cols])):
        if c < num_cols:
            if filled[c] == 2:
                raise ValueError("GramStructure: a column lies in more than two blocks.")
            col_source[c, filled[c]] = slot
            filled[c] += 1
    return row_position.astype(np.int32), col_source.astype(np.int32)


def gram_structure(
    row_cols: list[np.ndarray],
    rows_per_block: list[int],
    num_rows: int,
    num_cols: int,
    global_cols: np.ndarray,
    target_block: int = 24,
    row_index: np.ndarray | None = None,
    num_ineq: int = 0,
) -> GramStructure | None:
    """The GramStructure of a Jacobian from the column patterns of its banded rows, in band order.

    Arguments:
        row_cols: column indices of each banded row, in band (mesh) order.
        rows_per_block: sizes of the natural blocks (segments, phase junctions) those rows come in, in
            order.
        num_rows: number of equality rows m_e; the rows not in the band are the border.
        num_cols: number of columns N.
        global_cols: the columns to hold out of the banded part.
        target_block: consecutive natural blocks are merged into blocks of about this many rows.
        row_index: (len(row_cols),) the Jacobian row of each banded row; default rows 0, 1, ...
        num_ineq: 0 (default): the rows are equalities and the inequalities join the border in the
            solver. Otherwise the structure is of the slack-augmented Jacobian (`GramStructure.augmented`)
            with this many inequality rows: row num_rows + j is inequality j, whose slack is column
            num_cols + j (included by the caller in that row's `row_cols` when the row is banded).

    Returns:
        The structure, or None when the rows do not form a block-tridiagonal pattern (then the solver
        factorises densely).
    """
    num_rows, num_cols = num_rows + num_ineq, num_cols + num_ineq
    global_cols = np.unique(np.asarray(global_cols, dtype=int))
    is_global = np.zeros(num_cols, bool)
    is_global[global_cols] = True
    m1 = len(row_cols)
    if m1 == 0 or sum(rows_per_block) != m1:
        return None
    row_index = np.arange(m1) if row_index is None else np.asarray(row_index, dtype=np.int64)
    if row_index.shape != (m1,) or len(np.unique(row_index)) != m1 or np.any(row_index >= num_rows):
        raise ValueError(
            "gram_structure(row_index=...) must give one distinct row below num_rows per banded row."
        )
    # Merge natural blocks (segments) into blocks of about target_block rows.
    size = max(rows_per_block)
    per = max(1, target_block // size)
    starts = np.concatenate([[0], np.cumsum(rows_per_block)])
    nat = len(rows_per_block)
    groups = [(starts[i], starts[min(i + per, nat)]) for i in range(0, nat, per)]
    b = max(hi - lo for lo, hi in groups)
    rows = np.full((len(groups), b), num_rows, dtype=np.int64)
    block_of_row = np.empty(m1, dtype=np.int64)
    for k, (lo, hi) in enumerate(groups):
        rows[k, : hi - lo] = row_index[lo:hi]
        block_of_row[lo:hi] = k
    # Tridiagonal check: every local column's rows lie in at most two adjacent blocks.
    first = np.full(num_cols, np.iinfo(np.int64).max)
    last = np.full(num_cols, -1)
    for r, cols in enumerate(row_cols):
        cols = np.asarray(cols, dtype=int)
        cols = cols[~is_global[cols]]
        np.minimum.at(first, cols, block_of_row[r])
        np.maximum.at(last, cols, block_of_row[r])
    used = last >= 0
    if np.any(last[used] - first[used] > 1):
        return None
    per_block = [np.flatnonzero(used & (first <= k) & (last >= k)) for k in range(len(groups))]
    w = max(len(c) for c in per_block)
    block_cols = np.full((len(groups), w), num_cols, dtype=np.int64)
    for k, c in enumerate(per_block):
        block_cols[k, : len(c)] = c
    border = np.setdiff1d(np.arange(num_rows), row_index)
    # Worth it only when the blocks and the low-rank parts are small against m.
    if len(groups) < 3 or len(global_cols) + len(border) > num_rows // 2:
        return None
    row_position, col_source = _index_maps(rows, block_cols, global_cols, border, num_rows, num_cols)
    return GramStructure(
        jnp.asarray(np.asarray(rows, dtype=np.int32)),
        jnp.asarray(np.asarray(block_cols, dtype=np.int32)),
        jnp.asarray(np.asarray(global_cols, dtype=np.int32)),
        jnp.asarray(np.asarray(border, dtype=np.int32)),
        jnp.asarray(row_position),
        jnp.asarray(col_source),
        augmented=num_ineq > 0,
    )


# --------------------------------------------------------------------------------------------------------
# Block-tridiagonal Cholesky: B = L L^T, L lower block bidiagonal with diagonal blocks L_k and
# sub-diagonal blocks Ls[k] (block row k, column k - 1; Ls[0] = 0). The inverses Li[k] of the (small)
# diagonal blocks are kept, so that the sequential solves are matrix products (cheaper to compile and to
# run than a triangular solve per block).


def _btd_cholesky(D, E, R):
    """(Li, Ls, Y) of the block-tridiagonal SPD matrix B with diagonal blocks D (nb, b, b) and blocks
    E[k] = B[k, k - 1] (nb, b, b; E[0] = 0), and the forward substitution Y = L^{-1} R of the right-hand
    sides R (nb, b, q) in the same pass, one scan step per block."""
    b = D.shape[1]
    eye = jnp.eye(b, dtype=D.dtype)

    def step(carry, blocks):
        prev_inv, prev_y = carry
        Dk, Ek, Rk = blocks
        Ls = Ek @ prev_inv.T  # E_k L_{k-1}^{-T}
        Lk = cholesky(Dk - Ls @ Ls.T)
        Lk_inv = solve_lower(Lk, eye)
        yk = Lk_inv @ (Rk - Ls @ prev_y)
        return (Lk_inv, yk), (Lk_inv, Ls, yk)

    zero = jnp.zeros(R.shape[1:], R.dtype)
    _, (Li, Ls, Y) = lax.scan(step, (eye, zero), (D, E, R))
    return Li, Ls, Y


def _btd_forward(Li, Ls, r):
    """L^{-1} r for r of shape (nb, b, q)."""

    def forward(prev, blocks):
        Lik, Lsk, rk = blocks
        yk = Lik @ (rk - Lsk @ prev)
        return yk, yk

    zero = jnp.zeros(r.shape[1:], r.dtype)
    _, y = lax.scan(forward, zero, (Li, Ls, r))
    return y


def _btd_backward(Li, Ls, y):
    """L^{-T} y for y of shape (nb, b, q)."""
    Ls_next = jnp.concatenate([Ls[1:], jnp.zeros_like(Ls[:1])])

    def backward(nxt, blocks):
        Lik, Lsn, yk = blocks
        xk = Lik.T @ (yk - Lsn.T @ nxt)
        return xk, xk

    zero = jnp.zeros(y.shape[1:], y.dtype)
    _, x = lax.scan(backward, zero, (Li, Ls_next, y), reverse=True)
    return x


def _project(yg, c_chol, q):
    """P q = q - Y_G C^{-1} Y_G^T q (see the module docstring)."""
    if yg.shape[1] == 0:
        return q
    return q - yg @ cho_solve(c_chol, yg.T @ q)


class StructuredFactor(eqx.Module):
    """Factorisation for (A A^T + ridge I) y = r by the block structure (see the module docstring)."""

    banded_rows: Array
    border_rows: Array
    row_position: Array  # `GramStructure.row_position`
    Li: Array  # (nb, b, b) inverses of the diagonal blocks of B's Cholesky factor L
    Ls: Array  # (nb, b, b) its sub-diagonal blocks
    yg: Array  # (nb * b, k) Y_G = L^{-1} G
    c_chol: Array  # Cholesky of C = I + Y_G^T Y_G
    yx: Array  # (nb * b, r_2) P Y_12
    s_chol: Array  # Cholesky of the border Schur complement S

    def solve(self, r):
        """M^{-1} r for r of shape (m,) or (m, q)."""
        vector = r.ndim == 1
        r = r[:, None] if vector else r
        nb, b = self.Li.shape[:2]
        # Padding slots (index m) read zeros and are dropped on the way back.
        flat = self.banded_rows.reshape(-1)
        r1 = r.at[flat].get(mode="fill", fill_value=0)
        q = _btd_forward(self.Li, self.Ls, r1.reshape(nb, b, -1)).reshape(nb * b, -1)
        p = _project(self.yg, self.c_chol, q)
        y2 = r[self.border_rows]
        if self.border_rows.shape[0]:
            y2 = cho_solve(self.s_chol, y2 - self.yx.T @ q)
            p = p - self.yx @ y2
        t = _btd_backward(self.Li, self.Ls, p.reshape(nb, b, -1)).reshape(nb * b, -1)
        y = _in_row_order(self.row_position, t, y2)
        return y[:, 0] if vector else y


def take_filled(a, r, c):
    """a[r, c] for index arrays that broadcast, the padding indices (row m, column N) reading zeros."""
    return a.at[r, c].get(mode="fill", fill_value=0)


def block_entries(entry, structure: GramStructure, num_cols: int):
    """(own, prev, glob, border): `entry(r, c)` at the structure's blocks (see
    `stagejax.nlp._jacobian.BlockJacobian`). `entry` takes index arrays that broadcast; row m and column N,
    the structure's padding, must read zero."""
    rows, bc, cols = structure.banded_rows, structure.block_cols, structure.global_cols
    return (
        entry(rows[:, :, None], bc[:, None, :]),
        entry(rows[1:, :, None], bc[:-1, None, :]),
        entry(rows.reshape(-1)[:, None], cols[None, :]),
        entry(structure.border_rows[:, None], jnp.arange(num_cols)[None, :]),
    )


def structured_gram(a, structure: GramStructure, ridge, row_scale=None, col_mask=None) -> StructuredFactor:
    """Factor A A^T + ridge I, A = diag(row_scale) a diag(col_mask) (a: (m, N) dense; row_scale: (m,),
    default ones; col_mask: (N,) bool, default all True).

    `structure.border_rows` must list every row outside `structure.banded_rows` (the solver appends
    the inequality rows to it).
    """
    blocks = block_entries(lambda r, c: take_filled(a, r, c), structure, a.shape[1])
    return factor_blocks(*blocks, a.shape, structure, ridge, row_scale, col_mask)


def factor_blocks(
    own, prev, g1, a2, shape, structure: GramStructure, ridge, row_scale=None, col_mask=None
) -> StructuredFactor:
    """`structured_gram` from the Jacobian's blocks (`stagejax.nlp._jacobian.BlockJacobian`: own, prev,
    glob, border), scaling and masking only them."""
    m, N = shape
    dtype = own.dtype
    rows = structure.banded_rows
    nb, b = rows.shape
    flat = rows.reshape(-1)
    bc, cols, border = structure.block_cols, structure.global_cols, structure.border_rows
    row_scale = jnp.ones((m,), dtype) if row_scale is None else row_scale
    col_scale = jnp.ones((N,), dtype) if col_mask is None else col_mask.astype(dtype)

    def rs(r):
        return row_scale.at[r].get(mode="fill", fill_value=0)

    def cs(c):
        return col_scale.at[c].get(mode="fill", fill_value=0)

    own = own * rs(rows)[:, :, None] * cs(bc)[:, None, :]
    prev = prev * rs(rows[1:])[:, :, None] * cs(bc[:-1])[:, None, :]
    g1 = g1 * rs(flat)[:, None] * cs(cols)[None, :]
    a2 = a2 * row_scale[border][:, None] * col_scale[None, :]
    pad = (flat == m).astype(dtype)
    # Each block's rows on its own local columns, and on the previous block's (all they share with it).
    D = jnp.einsum("kiw,kjw->kij", own, own)
    D = D + (ridge + pad.reshape(nb, b))[:, :, None] * jnp.eye(b, dtype=dtype)
    E = jnp.einsum("kiw,kjw->kij", prev, own[:-1])
    E = jnp.concatenate([jnp.zeros((1, b, b), dtype), E])
    k, r2 = cols.shape[0], border.shape[0]
    m12 = _banded_times_border(own, g1, a2, structure)
    # L^{-1} [G, M_12]: the forward substitution rides along the factor's pass over the blocks.
    Li, Ls, y = _btd_cholesky(D, E, jnp.concatenate([g1, m12], axis=1).reshape(nb, b, k + r2))
    y = y.reshape(nb * b, k + r2)
    yg, y12 = y[:, :k], y[:, k:]
    c_chol = cholesky(jnp.eye(k, dtype=dtype) + yg.T @ yg)
    yx = _project(yg, c_chol, y12)
    schur = a2 @ a2.T + ridge * jnp.eye(r2, dtype=dtype) - y12.T @ yx
    s_chol = cholesky(0.5 * (schur + schur.T))
    return StructuredFactor(rows, border, structure.row_position, Li, Ls, yg, c_chol, yx, s_chol)


def _banded_times_border(own, g1, a2, structure: GramStructure):
    """M_12 = A_1 A_2^T (nb * b, r_2) from the blocks: each block's rows on its own local columns (all
    the local columns they touch) and the global part, against the border rows on the same columns."""
    bc, cols = structure.block_cols, structure.global_cols
    nb, b, _ = own.shape
    r2 = a2.shape[0]
    border_local = take_filled(a2, jnp.arange(r2)[:, None, None], bc[None, :, :])  # (r_2, nb, w)
    local = jnp.einsum("kbw,rkw->kbr", own, border_local).reshape(nb * b, r2)
    return local + g1 @ a2[:, cols].T


def augment(structure: GramStructure, num_eq: int, num_ineq: int) -> GramStructure:
    """The structure of the slack-augmented constraints (c(x), d(x) + s): inequality rows join the border
    and padding indices move to the new row count (a structure that is `augmented` already is returned as
    it is)."""
    if structure.augmented:
        return structure
    m = num_eq + num_ineq
    rows = jnp.where(structure.banded_rows >= num_eq, m, structure.banded_rows)
    border = jnp.concatenate(
        [structure.border_rows, jnp.arange(num_eq, m, dtype=structure.border_rows.dtype)]
    )
    # The inequality rows follow the border; their slack columns are in no block.
    banded_and_border = rows.size + structure.border_rows.shape[0]
    position = jnp.concatenate(
        [structure.row_position, jnp.arange(num_ineq, dtype=structure.row_position.dtype) + banded_and_border]
    )
    zero = structure.block_cols.size + structure.global_cols.shape[0]
    source = jnp.concatenate(
        [structure.col_source, jnp.full((num_ineq, 2), zero, structure.col_source.dtype)]
    )
    return GramStructure(rows, structure.block_cols, structure.global_cols, border, position, source)
