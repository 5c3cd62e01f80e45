"""Frozen dataclasses that are JAX pytrees.

Fields marked ``static_field()`` are part of the tree structure (hashable
configuration such as sample counts); every other field is a leaf, so a
sweep can ``jax.vmap`` over it.
"""

from __future__ import annotations

import dataclasses
from typing import Any, TypeVar

import jax

T = TypeVar("T")


def static_field(**kwargs: Any) -> Any:
    """A dataclass field that belongs to the tree structure, not its leaves."""
    metadata = dict(kwargs.pop("metadata", {}))
    metadata["static"] = True
    return dataclasses.field(metadata=metadata, **kwargs)


def pytree_dataclass(cls: type[T]) -> type[T]:
    """Make ``cls`` a frozen dataclass registered as a JAX pytree.

    Rebuilding from leaves (``tree_unflatten``, what every transformation
    does) bypasses ``__init__`` and so ``__post_init__``: the leaves of a
    gradient, a tangent or a batch are not robot parameters (a cotangent
    of a link length may be negative), and validating them would refuse a
    correct ``jax.grad`` with respect to the problem.  Construction by the
    user still validates.

    The class gets ``.replace(**changes)`` (as ``flax.struct.dataclass`` gives
    it): a copy with those fields changed, through ``dataclasses.replace``, so
    ``__init__`` and its checks run on the new values.  A class that defines
    its own ``replace`` (``GaitProblem``) keeps it.
    """
    cls = dataclasses.dataclass(frozen=True)(cls)
    if "replace" not in cls.__dict__:
        cls.replace = _replace
    fields = dataclasses.fields(cls)
    data = tuple(f.name for f in fields if not f.metadata.get("static", False))
    meta = tuple(f.name for f in fields if f.metadata.get("static", False))

    def flatten_with_keys(obj):
        children = [(jax.tree_util.GetAttrKey(n), getattr(obj, n)) for n in data]
        return children, tuple(getattr(obj, n) for n in meta)

    def flatten(obj):
        return [getattr(obj, n) for n in data], tuple(getattr(obj, n) for n in meta)

    def unflatten(aux, children):
        obj = object.__new__(cls)
        for name, value in zip(meta, aux, strict=True):
            object.__setattr__(obj, name, value)
        for name, value in zip(data, children, strict=True):
            object.__setattr__(obj, name, value)
        return obj

    jax.tree_util.register_pytree_with_keys(cls, flatten_with_keys, unflatten, flatten)
    return cls


def _replace(self: T, **changes: Any) -> T:
    """A copy with ``changes`` (field name -> new value); the other fields are shared."""
    return dataclasses.replace(self, **changes)
