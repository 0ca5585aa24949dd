"""Frozen dataclass pytrees (STYLE.md rule 1).

`pytree_dataclass` makes a frozen :func:`dataclasses.dataclass` and registers it with
:func:`jax.tree_util.register_dataclass`: every field is a traced leaf unless declared with
:func:`static_field`, which makes it part of the jit cache key (sizes, modes, names).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax


def static_field(default: Any = dataclasses.MISSING, **kwargs: Any) -> Any:
    """A field that is not traced: a size, a mode or a name."""
    return dataclasses.field(default=default, metadata={"static": True}, **kwargs)


def pytree_dataclass(cls: type) -> type:
    """Frozen dataclass registered as a pytree; `.replace(**changes)` returns a copy."""
    cls = dataclasses.dataclass(frozen=True)(cls)
    cls.replace = lambda self, **changes: dataclasses.replace(self, **changes)
    return jax.tree_util.register_dataclass(cls)
