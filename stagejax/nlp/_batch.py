"""Per-case control flow of a solve that may run vmapped: the select and the batched branch.

Under vmap a `lax.cond` on a per-case predicate becomes a select that computes both sides for every case.
With the vmap axis named (the loop schedule's `batch_axis`), a branch runs when its predicate holds for
some case of the batch, and each case selects its own result.
"""

import jax
import jax.numpy as jnp
from jax import lax

__all__ = ["branch", "deferred", "select"]


def select(pred, new, old):
    """Per-case select of two PyTrees of one structure; leaves that are the same array are kept as they are.

    Arguments:
        pred: a boolean scalar (per case under vmap).
        new, old: the PyTrees to choose from.

    Returns:
        `new` where `pred` holds, else `old`.
    """
    return jax.tree.map(lambda n, o: o if n is o else jnp.where(pred, n, o), new, old)


def branch(batch_axis: str | None, pred, true_fn, false_fn):
    """`lax.cond(pred, true_fn, false_fn)`, kept a branch in a batched solve.

    Arguments:
        batch_axis: the name of the vmap axis of a batched solve, or None.
        pred: a boolean scalar (per case under vmap).
        true_fn, false_fn: functions of no argument returning PyTrees of one structure.

    Returns:
        `true_fn()` where `pred` holds, else `false_fn()`.
    """
    if batch_axis is None:
        return lax.cond(pred, true_fn, false_fn)
    # The count over the axis is the same for every case, so this cond stays a cond under vmap.
    some = lax.psum(pred.astype(jnp.int32), batch_axis) > 0

    def chosen():  # the select too runs only when some case takes the branch
        return select(pred, true_fn(), false_fn())

    return lax.cond(some, chosen, false_fn)


def deferred(batch_axis: str | None, want, active):
    """Whether to act on `want` now: at once in an unbatched solve; in a batch, once every active case wants.

    Arguments:
        batch_axis: the name of the vmap axis of a batched solve, or None.
        want: a boolean scalar, whether this case wants to act.
        active: a boolean scalar, whether this case is still running.

    Returns:
        A boolean scalar.
    """
    if batch_axis is None:
        return want
    waiting = lax.psum(want.astype(jnp.int32), batch_axis)
    running = lax.psum(active.astype(jnp.int32), batch_axis)
    return want & (waiting == running)
