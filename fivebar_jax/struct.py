"""Frozen dataclasses registered as JAX pytrees (the role of ``flax.struct`` or MJX's
``PyTreeNode``): array fields are leaves, ``static_field`` ones are aux data (hashed, not traced).

    @pytree_dataclass
    class Gains:
        kp: Any
        mode: int = static_field(1)
"""

from __future__ import annotations

import dataclasses

import jax

__all__ = ["pytree_dataclass", "static_field"]


def pytree_dataclass(cls):
    """Frozen dataclass registered as a pytree; fields with metadata static=True are aux data.
    Adds ``replace(**changes)`` (dataclasses.replace) to the class."""
    if "replace" not in cls.__dict__:
        cls.replace = lambda self, **changes: dataclasses.replace(self, **changes)
    cls = dataclasses.dataclass(frozen=True)(cls)
    fields = dataclasses.fields(cls)
    data = [f.name for f in fields if not f.metadata.get("static", False)]
    meta = [f.name for f in fields if f.metadata.get("static", False)]
    return jax.tree_util.register_dataclass(cls, data_fields=data, meta_fields=meta)


def static_field(default):
    """A dataclass field that is pytree aux data (a branch selector, a size), not a leaf."""
    return dataclasses.field(default=default, metadata={"static": True})
