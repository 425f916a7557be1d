"""The slack-augmented Jacobian as ESGRA holds it: dense, or as the blocks of its Gram structure.

A problem with a Gram structure (stagejax/nlp/_gram.py) has a Jacobian A (m x N) whose entries outside a
few blocks are zero: each block of banded rows touches its own local columns (and, for the coupling to the
block before it, that block's), every banded row the few global columns, and the border rows anything.
`BlockJacobian` keeps only those entries, gathered once per evaluation; the solver's products, its
factorisation and the copies its loops make of the Jacobian then read a small fraction of the m x N
array. A problem without a structure keeps the dense array; the functions below take either.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array

from ._gram import GramStructure, block_entries, take_filled

__all__ = [
    "BlockJacobian",
    "blocks_from_entries",
    "column",
    "dense",
    "free_row_norms",
    "gather_blocks",
    "matvec",
    "rmatvec",
    "zero_jacobian",
    "zeros_like",
]


class BlockJacobian(eqx.Module):
    """The entries of a Jacobian that its Gram structure says may be nonzero.

    Fields:
        own: (nb, b, w) the rows of each block on the block's local columns (`structure.block_cols`).
        prev: (nb - 1, b, w) the rows of block k on the local columns of block k - 1.
        glob: (nb * b, k) the banded rows, in block order, on the global columns.
        border: (r_2, N) the border rows, whole.
        structure: the `GramStructure` (slack-augmented) the blocks follow.
        shape: (m, N) of the Jacobian.
    """

    own: Array
    prev: Array
    glob: Array
    border: Array
    structure: GramStructure
    shape: tuple[int, int] = eqx.field(static=True)

    @property
    def dtype(self):
        return self.own.dtype


def gather_blocks(a: Array, structure: GramStructure) -> BlockJacobian:
    """The `BlockJacobian` of the dense Jacobian a (m, N) under `structure`."""
    return blocks_from_entries(lambda r, c: take_filled(a, r, c), structure, a.shape)


def blocks_from_entries(entry, structure: GramStructure, shape: tuple[int, int]) -> BlockJacobian:
    """The `BlockJacobian` whose entries (r, c) are `entry(r, c)` (index arrays that broadcast; row m and
    column N, the structure's padding, must read zero)."""
    own, prev, glob, border = block_entries(entry, structure, shape[1])
    return BlockJacobian(own, prev, glob, border, structure, tuple(shape))


def matvec(jac: Array | BlockJacobian, v: Array) -> Array:
    """A v for v of shape (N,) or (N, q)."""
    if not isinstance(jac, BlockJacobian):
        return jac @ v
    vector = v.ndim == 1
    v = v[:, None] if vector else v
    st = jac.structure
    vb = v.at[st.block_cols].get(mode="fill", fill_value=0)  # (nb, w, q)
    banded = jnp.einsum("kbw,kwq->kbq", jac.own, vb).reshape(-1, v.shape[1]) + jac.glob @ v[st.global_cols]
    out = st.to_rows(banded, jac.border @ v)
    return out[:, 0] if vector else out


def rmatvec(jac: Array | BlockJacobian, y: Array) -> Array:
    """A^T y for y of shape (m,) or (m, q).

    A dense one is computed as y^T A: XLA's CPU backend copies a transposed operand of a matrix product into
    the transposed layout first, a pass over the whole Jacobian.
    """
    if not isinstance(jac, BlockJacobian):
        return y @ jac if y.ndim == 1 else (y.T @ jac).T
    vector = y.ndim == 1
    y = y[:, None] if vector else y
    st = jac.structure
    yb = y.at[st.banded_rows].get(mode="fill", fill_value=0)  # (nb, b, q)
    q = y.shape[1]
    local = jnp.einsum("kbw,kbq->kwq", jac.own, yb).reshape(-1, q)
    out = st.to_cols(local, jac.glob.T @ yb.reshape(-1, q)) + jac.border.T @ y[st.border_rows]
    return out[:, 0] if vector else out


def column(jac: Array | BlockJacobian, j) -> Array:
    """Column j of A (m,)."""
    if not isinstance(jac, BlockJacobian):
        return jac[:, j]
    return matvec(jac, (jnp.arange(jac.shape[1]) == j).astype(jac.dtype))


def dense(jac: Array | BlockJacobian) -> Array:
    """A as a dense (m, N) array."""
    if not isinstance(jac, BlockJacobian):
        return jac
    st = jac.structure
    rows, bc = st.banded_rows, st.block_cols
    # Padding indices (row m, column N) fall outside the array and are dropped; no entry is written twice.
    out = jnp.zeros(jac.shape, jac.dtype).at[rows[:, :, None], bc[:, None, :]].set(jac.own, mode="drop")
    out = out.at[rows.reshape(-1)[:, None], st.global_cols[None, :]].set(jac.glob, mode="drop")
    return out.at[st.border_rows].set(jac.border)


def zeros_like(jac: Array | BlockJacobian):
    """A Jacobian of the same kind and shape whose values are zero (the structure's indices are kept)."""
    if not isinstance(jac, BlockJacobian):
        return jnp.zeros_like(jac)
    return eqx.tree_at(
        lambda b: (b.own, b.prev, b.glob, b.border),
        jac,
        (
            jnp.zeros_like(jac.own),
            jnp.zeros_like(jac.prev),
            jnp.zeros_like(jac.glob),
            jnp.zeros_like(jac.border),
        ),
    )


def free_row_norms(jac: Array | BlockJacobian, free: Array) -> Array:
    """(m,) the squared norms of the rows of A over the free columns (mask free, (N,))."""
    mask = free.astype(jac.dtype)
    if not isinstance(jac, BlockJacobian):
        # One pass over the Jacobian, fused into the reduction (no masked copy of it).
        return jnp.sum(jac * jac * mask[None, :], axis=1)
    st = jac.structure
    local = jnp.einsum("kbw,kw->kb", jac.own * jac.own, mask.at[st.block_cols].get(mode="fill", fill_value=0))
    banded = local.reshape(-1) + (jac.glob * jac.glob) @ mask[st.global_cols]
    return st.to_rows(banded, (jac.border * jac.border) @ mask)


def zero_jacobian(structure: GramStructure | None, shape: tuple[int, int], dtype):
    """A zero Jacobian of the kind `Augmented.jacobian` returns (blocks when a structure is given)."""
    if structure is None:
        return jnp.zeros(shape, dtype)
    nb, b = structure.banded_rows.shape
    w = structure.block_cols.shape[1]
    return BlockJacobian(
        own=jnp.zeros((nb, b, w), dtype),
        prev=jnp.zeros((nb - 1, b, w), dtype),
        glob=jnp.zeros((nb * b, structure.global_cols.shape[0]), dtype),
        border=jnp.zeros((structure.border_rows.shape[0], shape[1]), dtype),
        structure=structure,
        shape=tuple(shape),
    )
