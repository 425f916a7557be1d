"""`lax.while_loop` for ESGRA's outer loops, written so that XLA compiles them without a costly analysis.

XLA's while-loop passes (the simplifier and loop-invariant code motion) look for the trip count of every
loop. When a loop's condition reads a single loop-carried value, the analysis takes it for the induction
variable and copies out everything the body computes that value from, to see whether it is a simple
increment. For ESGRA's outer loops that value is the `done` flag, computed from the whole iteration: the
copy holds the whole loop body, nested loops included, and the passes repeat it until their fixed
point. Most of the XLA time of a solve went there. A condition that reads a second carried value as well
makes the analysis stop at once: the loops below also read their iteration counter, which is never
negative (so the condition's value is unchanged).
"""

from __future__ import annotations

from collections.abc import Callable

from jax import lax


def while_running(running: Callable, body: Callable, init, counter: Callable):
    """`lax.while_loop(running, body, init)` whose condition also reads `counter(state) >= 0`.

    Arguments:
        running: the loop condition, a boolean scalar of the state.
        body: the loop body.
        init: the initial state.
        counter: the state's iteration counter (an integer scalar that starts at zero and only grows).
    """
    return lax.while_loop(lambda s: running(s) & (counter(s) >= 0), body, init)
