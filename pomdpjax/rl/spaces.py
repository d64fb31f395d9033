"""Action and observation spaces of the RL interface (gymnax's conventions).

A space says what a :class:`~pomdpjax.rl.env.GymEnv` accepts or emits::

    Discrete(n)                         # int32 scalars in [0, n)
    Box(low, high, shape, dtype)        # arrays of `shape`, low <= x <= high (float, int or bool)
    Dict({"a": space, ...})             # a dict of spaces
    Tuple((space, ...))                 # a tuple of spaces
    Tree(pytree_of_spaces)              # any pytree of spaces (NamedTuples, dataclasses)

Every space has ``sample(key)`` (one draw, an explicit key), ``contains(x) ->
bool[]`` (traceable: a wrong shape or dtype is a static ``False``), ``zeros()``
(a placeholder value inside the space), and the flat view the policy reads:
``flat_dim``, ``flatten(x) -> float32[flat_dim]`` (``Discrete`` one-hot, arrays
flattened, pytrees concatenated leaf by leaf) and ``flat_bounds() -> (low, high)``.

:func:`from_spec` builds a space from a model's ``action_spec`` /
``observation_spec`` (:mod:`pomdpjax.models.specs`: ``Discrete``, ``Box``, or a
pytree of ``jax.ShapeDtypeStruct``).
"""
from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from pomdpjax.models import specs

__all__ = ["Space", "Discrete", "Box", "Tree", "Dict", "Tuple", "from_spec"]


class Space:
    """Base class of spaces (documentation and ``isinstance`` checks)."""

    shape: tuple = ()
    dtype: Any = None

    def sample(self, key: jax.Array) -> Any:
        raise NotImplementedError

    def contains(self, x: Any) -> jax.Array:
        raise NotImplementedError

    def zeros(self) -> Any:
        raise NotImplementedError

    @property
    def flat_dim(self) -> int:
        raise NotImplementedError

    def flatten(self, x: Any) -> jax.Array:
        raise NotImplementedError

    def flat_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        raise NotImplementedError


def _same_structure(x: Any, shape: tuple, kind: str) -> bool:
    """Static test: ``x`` is an array of ``shape`` whose dtype is of ``kind``."""
    if not hasattr(x, "shape") and not isinstance(x, (bool, int, float, np.number)):
        return False
    a = jnp.asarray(x) if not hasattr(x, "dtype") else x
    if tuple(a.shape) != tuple(shape):
        return False
    if kind == "int":
        return bool(jnp.issubdtype(a.dtype, jnp.integer))
    if kind == "bool":
        return a.dtype == jnp.bool_ or bool(jnp.issubdtype(a.dtype, jnp.integer))
    return bool(jnp.issubdtype(a.dtype, jnp.number)) or a.dtype == jnp.bool_


class Discrete(Space):
    """The integers ``0 .. n-1`` as int32 scalars.

    Attributes:
      n: the number of values, a positive int.
    """

    def __init__(self, n: int):
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n <= 0:
            raise ValueError(f"Discrete(n): n must be a positive int, got {n!r}")
        self.n = int(n)
        self.shape = ()
        self.dtype = jnp.dtype(jnp.int32)

    def __repr__(self) -> str:
        return f"Discrete({self.n})"

    def __eq__(self, other: Any) -> bool:
        return isinstance(other, Discrete) and other.n == self.n

    def __hash__(self) -> int:
        return hash(("Discrete", self.n))

    def sample(self, key: jax.Array) -> jax.Array:
        """int32[]: uniform over ``0 .. n-1``."""
        return jax.random.randint(key, (), 0, self.n, jnp.int32)

    def contains(self, x: Any) -> jax.Array:
        """bool[]: ``x`` is an integer scalar in ``[0, n)`` (traceable)."""
        if not _same_structure(x, (), "int"):
            return jnp.asarray(False)
        x = jnp.asarray(x)
        return (x >= 0) & (x < self.n)

    def zeros(self) -> jax.Array:
        """int32[]: 0."""
        return jnp.zeros((), jnp.int32)

    @property
    def flat_dim(self) -> int:
        return self.n

    def flatten(self, x: Any) -> jax.Array:
        """float32[n]: the one-hot vector of ``x``."""
        return jax.nn.one_hot(x, self.n, dtype=jnp.float32)

    def flat_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        return np.zeros(self.n, np.float32), np.ones(self.n, np.float32)


def _dtype_limits(dtype: Any) -> tuple[float, float]:
    if dtype == jnp.bool_:
        return 0, 1
    if jnp.issubdtype(dtype, jnp.integer):
        info = jnp.iinfo(dtype)
        return int(info.min), int(info.max)
    return -np.inf, np.inf


class Box(Space):
    """Arrays of a fixed ``shape`` and ``dtype`` with ``low <= x <= high``.

    Attributes:
      low, high: numpy arrays of ``shape`` (float64 for float dtypes, the dtype's
        own limits where a bound is ``None``: ``-inf``/``inf``, the integer range,
        0/1 for bool).
      shape: tuple of ints.
      dtype: a float, integer or bool dtype (default float32).
    """

    def __init__(self, low: Any = None, high: Any = None, shape: Any = None,
                 dtype: Any = jnp.float32):
        self.dtype = jnp.dtype(dtype)
        if shape is None:                                   # np.shape(None) == ()
            shape = np.broadcast_shapes(np.shape(low), np.shape(high))
        if isinstance(shape, (int, np.integer)):
            shape = (shape,)
        self.shape = tuple(int(d) for d in shape)
        lo_d, hi_d = _dtype_limits(self.dtype)
        kind = np.float64 if jnp.issubdtype(self.dtype, jnp.floating) else np.int64
        try:
            low = np.asarray(lo_d if low is None else low, kind)
            high = np.asarray(hi_d if high is None else high, kind)
            self.low = np.broadcast_to(low, self.shape).copy()
            self.high = np.broadcast_to(high, self.shape).copy()
        except ValueError:
            raise ValueError(f"Box: low/high of shapes {np.shape(low)}/{np.shape(high)} do not "
                             f"broadcast to shape {self.shape}") from None
        if np.any(self.low > self.high):
            raise ValueError(f"Box: low must be <= high everywhere, got low={low} high={high}")

    def __repr__(self) -> str:
        return f"Box(shape={self.shape}, dtype={self.dtype})"

    def __eq__(self, other: Any) -> bool:
        return (isinstance(other, Box) and other.shape == self.shape and other.dtype == self.dtype
                and np.array_equal(other.low, self.low) and np.array_equal(other.high, self.high))

    def __hash__(self) -> int:
        return hash((self.shape, str(self.dtype), self.low.tobytes(), self.high.tobytes()))

    def _kind(self) -> str:
        if self.dtype == jnp.bool_:
            return "bool"
        return "int" if jnp.issubdtype(self.dtype, jnp.integer) else "float"

    def sample(self, key: jax.Array) -> jax.Array:
        """One draw of ``shape`` and ``dtype``: uniform where both bounds are finite,
        a standard normal (folded onto the bounded side) elsewhere; integers
        uniform over ``[low, high]`` (clipped to +-2^30); bool a fair coin."""
        kind = self._kind()
        if kind == "bool":
            return jax.random.bernoulli(key, 0.5, self.shape)
        if kind == "int":
            lo = np.clip(self.low, -2 ** 30, 2 ** 30)
            hi = np.clip(self.high, -2 ** 30, 2 ** 30) + 1
            return jax.random.randint(key, self.shape, lo, hi, self.dtype)
        k_u, k_n = jax.random.split(key)
        lo, hi = self.low, self.high
        finite = np.isfinite(lo) & np.isfinite(hi)
        u = jax.random.uniform(k_u, self.shape, jnp.float32,
                               jnp.asarray(np.where(finite, lo, 0.0), jnp.float32),
                               jnp.asarray(np.where(finite, hi, 1.0), jnp.float32))
        z = jax.random.normal(k_n, self.shape, jnp.float32)
        z = jnp.where(np.isfinite(lo), lo + jnp.abs(z), jnp.where(np.isfinite(hi), hi - jnp.abs(z), z))
        return jnp.where(finite, u, z).astype(self.dtype)

    def contains(self, x: Any) -> jax.Array:
        """bool[]: ``x`` has this shape and a compatible dtype, holds no NaN and
        lies within ``[low, high]`` (traceable)."""
        if not _same_structure(x, self.shape, self._kind()):
            return jnp.asarray(False)
        x = jnp.asarray(x)
        if self._kind() == "float" or x.dtype == jnp.bool_:
            x = x.astype(self.dtype if self._kind() == "float" else jnp.int32)
        lim = _dtype_limits(x.dtype)
        lo = jnp.asarray(np.clip(self.low, *lim), x.dtype)
        hi = jnp.asarray(np.clip(self.high, *lim), x.dtype)
        ok = (x >= lo) & (x <= hi)
        return jnp.all(ok)

    def zeros(self) -> jax.Array:
        """Zeros of ``shape`` and ``dtype``, clipped into ``[low, high]``."""
        return jnp.asarray(np.clip(np.zeros(self.shape), self.low, self.high), self.dtype)

    @property
    def flat_dim(self) -> int:
        return int(np.prod(self.shape, dtype=np.int64))

    def flatten(self, x: Any) -> jax.Array:
        """float32[prod(shape)]: ``x`` cast to float32 and flattened."""
        return jnp.ravel(jnp.asarray(x)).astype(jnp.float32)

    def flat_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        return (self.low.ravel().astype(np.float32), self.high.ravel().astype(np.float32))


def _is_space(x: Any) -> bool:
    return isinstance(x, Space)


class Tree(Space):
    """A pytree of spaces; its values are pytrees of the same structure.

    Attributes:
      spaces: the pytree of spaces (a dict, tuple, NamedTuple, dataclass, ...).
    """

    def __init__(self, spaces: Any):
        leaves, self.treedef = jax.tree_util.tree_flatten(spaces, is_leaf=_is_space)
        bad = [type(s).__name__ for s in leaves if not _is_space(s)]
        if bad:
            raise TypeError(f"{type(self).__name__}: every leaf must be a Space, got {bad[0]}")
        self.spaces = spaces
        self.leaves = tuple(leaves)

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.spaces!r})"

    def __eq__(self, other: Any) -> bool:
        return isinstance(other, Tree) and other.treedef == self.treedef and other.leaves == self.leaves

    def __hash__(self) -> int:
        return hash((self.treedef, self.leaves))

    def sample(self, key: jax.Array) -> Any:
        """One draw per leaf space, each with its own key split from ``key``."""
        keys = jax.random.split(key, max(len(self.leaves), 1))
        return self.treedef.unflatten([s.sample(k) for s, k in zip(self.leaves, keys)])

    def _leaves_of(self, x: Any) -> list | None:
        """The subtrees of ``x`` at this tree's leaf spaces (``None`` when ``x``
        does not have the tree's structure down to them)."""
        try:
            return self.treedef.flatten_up_to(x)
        except (ValueError, TypeError):
            return None

    def contains(self, x: Any) -> jax.Array:
        """bool[]: ``x`` has this pytree structure and every leaf is in its space."""
        leaves = self._leaves_of(x)
        if leaves is None:
            return jnp.asarray(False)
        ok = jnp.asarray(True)
        for s, v in zip(self.leaves, leaves):
            ok = ok & s.contains(v)
        return ok

    def zeros(self) -> Any:
        return self.treedef.unflatten([s.zeros() for s in self.leaves])

    @property
    def flat_dim(self) -> int:
        return sum(s.flat_dim for s in self.leaves)

    def flatten(self, x: Any) -> jax.Array:
        """float32[flat_dim]: the leaves' flat views, concatenated in pytree order."""
        leaves = self._leaves_of(x)
        if leaves is None:
            raise TypeError(f"flatten: expected a value of structure {self.treedef}, "
                            f"got {jax.tree_util.tree_structure(x)}")
        parts = [s.flatten(v) for s, v in zip(self.leaves, leaves)]
        return jnp.concatenate(parts) if parts else jnp.zeros((0,), jnp.float32)

    def flat_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        bounds = [s.flat_bounds() for s in self.leaves]
        if not bounds:
            return np.zeros(0, np.float32), np.zeros(0, np.float32)
        return (np.concatenate([b[0] for b in bounds]), np.concatenate([b[1] for b in bounds]))


class Dict(Tree):
    """A dict of spaces (values are dicts with the same keys)."""

    def __init__(self, spaces: dict):
        if not isinstance(spaces, dict):
            raise TypeError(f"Dict(spaces): spaces must be a dict, got {type(spaces).__name__}")
        super().__init__(dict(spaces))


class Tuple(Tree):
    """A tuple of spaces (values are tuples of the same length)."""

    def __init__(self, spaces: Any):
        super().__init__(tuple(spaces))


def _leaf_space(spec: Any) -> Space:
    if isinstance(spec, Space):
        return spec
    if isinstance(spec, specs.Discrete):
        return Discrete(spec.n)
    if isinstance(spec, specs.Box):
        return Box(spec.low_array, spec.high_array, spec.shape, spec.dtype)
    if hasattr(spec, "shape") and hasattr(spec, "dtype"):
        return Box(None, None, tuple(spec.shape), spec.dtype)
    raise TypeError(f"from_spec: cannot build a space from {type(spec).__name__} {spec!r}: "
                    "expected specs.Discrete, specs.Box, a jax.ShapeDtypeStruct or a pytree of them")


def _is_spec_leaf(x: Any) -> bool:
    return isinstance(x, (Space, specs.Discrete, specs.Box, jax.ShapeDtypeStruct))


def from_spec(spec: Any) -> Space:
    """The space of a model's ``action_spec`` / ``observation_spec``.

    ``specs.Discrete(n)`` -> :class:`Discrete`; ``specs.Box`` -> :class:`Box` with
    its bounds; a ``jax.ShapeDtypeStruct`` -> :class:`Box` bounded by its dtype's
    limits; a pytree of these -> :class:`Tree` (a dict -> :class:`Dict`, a plain
    tuple -> :class:`Tuple`).

    Raises:
      TypeError: a leaf that is none of these.
    """
    if _is_spec_leaf(spec):
        return _leaf_space(spec)
    spaces = jax.tree_util.tree_map(_leaf_space, spec, is_leaf=_is_spec_leaf)
    if type(spec) is dict:
        return Dict(spaces)
    if type(spec) is tuple:
        return Tuple(spaces)
    return Tree(spaces)
