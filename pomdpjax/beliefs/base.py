"""The belief interface.

A belief is a pytree dataclass with two pure methods::

    sample(key)                                  -> state
    update(key, model, action, observation)      -> belief   (same pytree structure)

Its structure (shapes, static fields) never changes across an update, so a belief
is a valid ``lax.scan`` carry and batches with ``vmap``. Diagnostics of the last
update (particles invented by reinvigoration, effective sample size) live in the
belief's own fields, so they flow out of a scan with it.

Any user class that subclasses :class:`Belief` (or just provides the two methods
and is a pytree) works wherever a belief is accepted.
"""
from __future__ import annotations

from typing import Any

import jax

__all__ = ["Belief"]


class Belief:
    """Base class of beliefs (documentation and ``isinstance`` checks)."""

    def sample(self, key: jax.Array) -> Any:
        raise NotImplementedError

    def update(self, key: jax.Array, model: Any, action: jax.Array, observation: Any) -> "Belief":
        raise NotImplementedError
