"""Packing the fused kernel's inputs: every parameter component is per robot (a row of B
values, loaded as a (BLOCK,) array), shared by the batch and traced (loaded as a scalar from
one vector), or shared and concrete (a constant compiled into the kernel: no load, no register,
constant folding). The constants enter as NumPy scalars of the kernel's dtype, never as Python
floats: Pallas' Triton lowering evaluates a transcendental function of a weakly typed float in
float32."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from fivebar_jax.control import ctc as ctl
from fivebar_jax.model.params import ActuatorParams, FiveBarParams


@dataclasses.dataclass(frozen=True)
class Slot:
    kind: str  # "row", "shared" or "const"
    index: int = -1
    value: float = 0.0


def as_dtype(x, dtype):
    """x in ``dtype``: a NumPy array when x is concrete (so it can become a kernel constant,
    also while an outer jit traces), else a traced jax array."""
    try:
        return np.asarray(x, dtype)
    except jax.errors.TracerArrayConversionError:
        return jnp.asarray(x, dtype)


class Packer:
    def __init__(self, dtype):
        self.dtype = dtype
        self.shared, self.rows, self.batch = [], [], None

    def leaf(self, x, ndim, name):
        """Slots of one leaf whose per-robot rank is ``ndim``: a nested tuple of Slot in the
        leaf's per-robot shape (a single Slot for a scalar leaf)."""
        x = as_dtype(x, self.dtype)
        if x.ndim == ndim + 1:
            if self.batch is None:
                self.batch = x.shape[0]
            elif x.shape[0] != self.batch:
                raise ValueError(f"{name}: batch axis of {x.shape[0]} robots, but another "
                                 f"input has {self.batch}")
            return self._split(x, ndim, batched=True)
        if x.ndim != ndim:
            raise ValueError(f"{name}: expected rank {ndim} (one robot) or {ndim + 1} (leading "
                             f"batch axis), got shape {x.shape}")
        return self._split(x, ndim, batched=False)

    def _split(self, x, ndim, batched):
        if ndim == 0:
            if not batched and isinstance(x, (np.ndarray, np.generic)):
                return Slot("const", value=float(x))
            store = self.rows if batched else self.shared
            store.append(jnp.asarray(x))
            return Slot("row" if batched else "shared", index=len(store) - 1)
        n = x.shape[1] if batched else x.shape[0]
        return tuple(self._split(x[:, i] if batched else x[i], ndim - 1, batched)
                     for i in range(n))

    def tree(self, tree, reference, name):
        """Slots for every leaf of ``tree``; per-robot ranks from the same leaf of
        ``reference`` (a one-robot instance of the same pytree type)."""
        leaves, treedef = jax.tree_util.tree_flatten_with_path(tree)
        ref_leaves = jax.tree_util.tree_leaves(reference)
        if len(leaves) != len(ref_leaves):
            raise ValueError(f"{name}: expected {len(ref_leaves)} array leaves, got "
                             f"{len(leaves)}")
        slots = [self.leaf(x, np.ndim(r), name + jax.tree_util.keystr(path))
                 for (path, x), r in zip(leaves, ref_leaves)]
        return jax.tree_util.tree_unflatten(treedef, slots)


def gains_per_robot_rank(gains: ctl.Gains, dtype) -> ctl.Gains:
    """Gains with scalar (both joints) entries broadcast to (2,); (B, 2) stays batched."""
    def fix(name):
        v = as_dtype(getattr(gains, name), dtype)
        if v.ndim == 0:
            return np.broadcast_to(v, (2,)) if isinstance(v, np.ndarray) else jnp.broadcast_to(
                v, (2,))
        if v.shape[-1] != 2:
            raise ValueError(f"gains.{name}: expected shape (2,) or (B, 2), got {v.shape}")
        return v
    return ctl.Gains(kp=fix("kp"), kv=fix("kv"), ki=fix("ki"))


def kernel_params(p: FiveBarParams) -> FiveBarParams:
    """The four com_angle values as a tuple (``closed_form`` reads them link by link; a
    stacked vector does not lower to Triton)."""
    return p.replace(com_angle=tuple(p.com_angle[i] for i in range(len(p.com_angle))))


def joint_actuator(a: ActuatorParams, j: int) -> ActuatorParams:
    return ActuatorParams(**{f.name: getattr(a, f.name)[j] for f in dataclasses.fields(a)})
