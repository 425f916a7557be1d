"""A PyTree passed once per distinct array: the bound methods of one problem hold its arrays many times.

An NLP's functions are bound methods of one transcribed problem, and that problem holds a vehicle shared by
its phases, so the PyTree of an NLP holds each array of the problem several times (a VLM-1 NLP: 1 164 array
leaves, 63 distinct arrays). Wherever such a PyTree crosses a JAX boundary that flattens it (a jit, a custom
derivative rule), every copy becomes a separate input, and every loop of the program that reads a copy
carries it in its state: the solve's loops carried hundreds of small arrays, which XLA's passes then spent
much of the compile time finding to be the same. `distinct_arrays` gives the distinct array leaves (by
identity) and a static `Aliases` that puts the PyTree back together from them, with the sharing it had.
"""

from __future__ import annotations

import equinox as eqx
import jax

__all__ = ["Aliases", "distinct_arrays"]


class Aliases(eqx.Module):
    """How to rebuild a PyTree from its distinct array leaves (static: hashable, no arrays).

    Fields:
        treedef: the PyTree's structure.
        index: per leaf, its position among the distinct arrays, or None for a leaf that is not an array.
        others: per leaf, the leaf itself where it is not an array, else None.
    """

    treedef: object = eqx.field(static=True)
    index: tuple = eqx.field(static=True)
    others: tuple = eqx.field(static=True)

    def rebuild(self, arrays) -> object:
        """The PyTree with `arrays` (one per distinct array, in order) at its array leaves."""
        leaves = [o if i is None else arrays[i] for i, o in zip(self.index, self.others, strict=True)]
        return jax.tree.unflatten(self.treedef, leaves)

    def rebuild_tangent(self, tangents) -> object:
        """A tangent PyTree of the same structure: `tangents[i]` at the leaves of array i (None: zero),
        None at the leaves that are not arrays."""
        leaves = [None if i is None else tangents[i] for i in self.index]
        return jax.tree.unflatten(self.treedef, leaves)


def distinct_arrays(tree) -> tuple[list, Aliases]:
    """(arrays, aliases): the distinct array leaves of `tree`, first occurrence first, and its `Aliases`."""
    leaves, treedef = jax.tree.flatten(tree)
    position: dict[int, int] = {}
    arrays, index, others = [], [], []
    for leaf in leaves:
        if eqx.is_array(leaf):
            if id(leaf) not in position:
                position[id(leaf)] = len(arrays)
                arrays.append(leaf)
            index.append(position[id(leaf)])
            others.append(None)
        else:
            index.append(None)
            others.append(leaf)
    return arrays, Aliases(treedef, tuple(index), tuple(others))
