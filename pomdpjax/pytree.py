"""Frozen dataclasses registered as JAX pytrees.

Every model, belief and result in pomdpjax is one of these. Fields are pytree
leaves (arrays: vmappable, differentiable) unless declared with
:func:`static_field`, in which case they are hashable metadata that is part of the
treedef (sizes, flags, user callables). Changing a static field retraces a jitted
function; changing a leaf does not.
"""
from __future__ import annotations

import dataclasses
from typing import Any, TypeVar

import jax
import numpy as np

T = TypeVar("T")

__all__ = ["pytree_dataclass", "static_field", "replace", "device_array"]


def device_array(x: Any, dtype: Any) -> jax.Array:
    """``x`` (anything ``np.asarray`` takes) as a device array of ``dtype``, converted
    on the host and copied with ``jax.device_put``.

    ``jnp.asarray`` of a NumPy array compiles a small XLA program for each new
    shape and dtype (jax 0.10: a copy, or a dtype conversion), 10-30 ms each on a
    CPU; a cold ``pbvi`` run on TagAvoid compiled 56 such programs (2.5 s of its
    20.7 s). ``device_put`` of a host array compiles nothing."""
    return jax.device_put(np.asarray(x, dtype))


def static_field(**kwargs: Any) -> Any:
    """A dataclass field that is static metadata rather than a pytree leaf."""
    metadata = dict(kwargs.pop("metadata", {}) or {})
    metadata["static"] = True
    return dataclasses.field(metadata=metadata, **kwargs)


def pytree_dataclass(cls: type[T]) -> type[T]:
    """Make ``cls`` a frozen dataclass and register it as a pytree.

    Fields made with :func:`static_field` become metadata; the others are children.
    """
    cls = dataclasses.dataclass(frozen=True)(cls)
    fields = dataclasses.fields(cls)
    data = [f.name for f in fields if not f.metadata.get("static", False)]
    meta = [f.name for f in fields if f.metadata.get("static", False)]
    jax.tree_util.register_dataclass(cls, data_fields=data, meta_fields=meta)
    return cls


def replace(obj: T, **changes: Any) -> T:
    """``dataclasses.replace`` for pytree dataclasses."""
    return dataclasses.replace(obj, **changes)
