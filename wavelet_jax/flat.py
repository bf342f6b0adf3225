"""The trained parameters as one flat float32 vector (the train state's only parameter layout).

``FlatParams.of(params)`` ravels every leaf in tree order into one vector (each leaf at a multiple of
``ALIGN`` entries) with the static ``FlatLayout``; ``.tree()`` gives the tree back through one split,
whose transpose is one concatenation, so the gradient is one vector too.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

ALIGN = 64  # float32 entries (256 bytes): where each leaf starts in the vector


@dataclasses.dataclass(frozen=True)
class FlatLayout:
    """Where each leaf of a parameter tree lives in the flat vector (hashable: static under jit).

    Each leaf starts at a multiple of ``align`` entries, the rest of its last block zeros, so a slice
    that XLA hands to a library call (cuDNN, cuBLAS) as a view is aligned like an array of its own."""

    treedef: Any  # jax.tree_util.PyTreeDef
    shapes: tuple[tuple[int, ...], ...]
    align: int = ALIGN

    @classmethod
    def of(cls, tree, align: int = ALIGN) -> "FlatLayout":
        leaves, treedef = jax.tree.flatten(tree)
        for path, leaf in jax.tree_util.tree_leaves_with_path(tree):
            if jnp.dtype(leaf.dtype) != jnp.float32:
                raise ValueError(
                    f"FlatLayout: parameter {jax.tree_util.keystr(path)} is {jnp.dtype(leaf.dtype)}; "
                    "the flat parameter vector holds float32 leaves only"
                )
        if int(align) < 1:
            raise ValueError(f"FlatLayout: align must be >= 1, got {align}")
        return cls(treedef, tuple(tuple(int(d) for d in leaf.shape) for leaf in leaves), int(align))

    @property
    def sizes(self) -> tuple[int, ...]:
        """Each leaf's number of values."""
        return tuple(math.prod(s) for s in self.shapes)

    @property
    def spans(self) -> tuple[int, ...]:
        """Each leaf's run of the vector: its size rounded up to a multiple of ``align``."""
        return tuple(-(-n // self.align) * self.align for n in self.sizes)

    @property
    def size(self) -> int:
        """The vector's length (padding included)."""
        return sum(self.spans)

    @property
    def offsets(self) -> tuple[int, ...]:
        """Start of each leaf in the vector."""
        return tuple(int(o) for o in np.cumsum((0,) + self.spans[:-1]))

    def flatten(self, tree) -> jax.Array:
        """``tree``'s leaves in one float32 vector; leading axes beyond the layout's (seeds) are kept."""
        leaves, treedef = jax.tree.flatten(tree)
        if treedef != self.treedef:
            raise ValueError(f"FlatLayout.flatten: the tree's structure {treedef} is not the layout's {self.treedef}")
        if not leaves:
            return jnp.zeros((0,), jnp.float32)
        lead = jnp.shape(leaves[0])[: jnp.ndim(leaves[0]) - len(self.shapes[0])]
        parts = []
        for leaf, shape, n, span in zip(leaves, self.shapes, self.sizes, self.spans):
            if tuple(jnp.shape(leaf)) != tuple(lead) + shape:
                raise ValueError(f"FlatLayout.flatten: a leaf of shape {jnp.shape(leaf)} where the layout has {tuple(lead) + shape}")
            parts.append(jnp.reshape(jnp.asarray(leaf, jnp.float32), tuple(lead) + (-1,)))
            if span > n:
                parts.append(jnp.zeros(tuple(lead) + (span - n,), jnp.float32))
        return jnp.concatenate(parts, axis=-1)

    def unflatten(self, flat: jax.Array):
        """The parameter tree of ``flat`` (``[..., P]``; its leading axes go before each leaf's shape).

        One ``jnp.split`` rather than slices: its transpose is one concatenation (a slice's is a
        full-length pad per leaf)."""
        if flat.shape[-1] != self.size:
            raise ValueError(f"FlatLayout.unflatten: a vector of {flat.shape[-1]} values for a layout of {self.size}")
        lead = tuple(flat.shape[:-1])
        cuts, which, pos = [], [], 0
        for n, span in zip(self.sizes, self.spans):
            which.append(len(cuts))  # the piece that starts here
            cuts.append(pos + n)
            if span > n:
                cuts.append(pos + span)  # the padding is a piece of its own
            pos += span
        parts = jnp.split(flat, cuts[:-1], axis=-1) if len(cuts) > 1 else [flat]
        leaves = [parts[w].reshape(lead + s) for w, s in zip(which, self.shapes)]
        return jax.tree.unflatten(self.treedef, leaves)

    def segments(self, mask_tree) -> tuple[tuple[int, int], ...]:
        """The ``[start, stop)`` runs of the vector whose leaves are False in ``mask_tree`` (a bool per
        leaf, structured like the parameters), adjacent leaves merged."""
        flags, treedef = jax.tree.flatten(mask_tree)
        if treedef != self.treedef:
            raise ValueError(f"FlatLayout.segments: the mask's structure {treedef} is not the layout's {self.treedef}")
        runs: list[list[int]] = []
        for flag, start, size in zip(flags, self.offsets, self.spans):
            if bool(flag) or size == 0:
                continue
            if runs and runs[-1][1] == start:
                runs[-1][1] = start + size
            else:
                runs.append([start, start + size])
        return tuple((a, b) for a, b in runs)


@flax.struct.dataclass
class FlatParams:
    """A parameter tree held as one float32 vector ``flat`` (``[P]``, or ``[S, P]`` for S seeds)."""

    flat: jax.Array
    layout: FlatLayout = flax.struct.field(pytree_node=False)

    @classmethod
    def of(cls, tree, layout: FlatLayout | None = None) -> "FlatParams":
        layout = FlatLayout.of(tree) if layout is None else layout
        return cls(flat=layout.flatten(tree), layout=layout)

    def tree(self):
        """The parameter tree (leaves with the vector's leading axes first)."""
        return self.layout.unflatten(self.flat)
