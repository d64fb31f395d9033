"""Action and observation specs: what a model accepts and what it emits.

Every model has an ``action_spec`` (by default ``Discrete(num_actions)``) and an
``observation_spec`` (by default the shapes and dtypes of ``observe``'s output,
found with ``jax.eval_shape``; a finite model says ``Discrete(num_obs)``)::

    Discrete(n)                          # int32 scalars in [0, n)
    Box(shape, dtype, low, high)         # float arrays of `shape`, low <= a <= high

Specs are frozen, hashable values, so they can be static fields of a model.
``spec.check(value, name)`` raises a clear error on a concrete value that does not
fit (host checks: skipped for values traced inside ``jit`` / ``vmap`` / ``grad``,
except the static shape and dtype of a ``Box`` action); ``spec.contains(value)``
is the traceable test (a bool array) for code that must flag invalid actions
inside ``jit``; ``spec.cast(value)`` converts to the spec's dtype.

Tree planners branch on a finite action set and call :func:`require_discrete`,
which raises ``TypeError`` for a ``Box`` model. :func:`check_compatible` checks
that an agent's model and the environment's agree on both specs.

Example::

    import jax.numpy as jnp
    from pomdpjax.models.specs import Box, Discrete
    Discrete(3).check(2)                                  # fine
    box = Box((2,), jnp.float32, low=-1.0, high=1.0)
    box.check(jnp.array([0.5, -0.2]))                      # fine
    box.check(jnp.array([2.0, 0.0]))                       # ValueError: above high
"""
from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["Discrete", "Box", "Spec", "is_concrete", "get_action_spec",
           "get_observation_spec", "require_discrete", "check_compatible"]


def is_concrete(x: Any) -> bool:
    """True when ``x`` holds a value now (not a tracer inside jit/vmap/grad)."""
    return not isinstance(x, jax.core.Tracer)


def _index_text(idx: tuple) -> str:
    return f" at index {idx}" if idx else ""


@dataclasses.dataclass(frozen=True)
class Discrete:
    """A finite set of integers ``0 .. n-1`` (int32 scalars).

    Attributes:
      n: the number of values, a positive int.
    """

    n: int

    def __post_init__(self):
        if isinstance(self.n, bool) or not isinstance(self.n, (int, np.integer)) or self.n <= 0:
            raise ValueError(f"Discrete(n): n must be a positive int, got {self.n!r}")
        object.__setattr__(self, "n", int(self.n))

    shape = ()
    dtype = jnp.dtype(jnp.int32)

    def check(self, value: Any, name: str = "action") -> None:
        """Raise ``TypeError`` (not an integer) or ``ValueError`` (outside
        ``[0, n)``, naming the first offending index of an array) on a concrete
        ``value``; traced values are left alone."""
        if not is_concrete(value):
            return
        a = np.asarray(value)
        if not np.issubdtype(a.dtype, np.integer):
            raise TypeError(f"{name} must be an integer in [0, {self.n}), got dtype {a.dtype}"
                            + (f" (value {a.item()!r})" if a.ndim == 0 and a.dtype != object else ""))
        bad = (a < 0) | (a >= self.n)
        if np.any(bad):
            idx = tuple(np.argwhere(np.atleast_1d(bad))[0].tolist()) if a.ndim else ()
            val = a[idx] if a.ndim else a
            raise ValueError(f"{name}={int(val)}{_index_text(idx)} is out of range: expected an "
                             f"integer in [0, {self.n})")

    def contains(self, value: Any) -> jax.Array:
        """bool array (traceable): ``0 <= value < n`` elementwise."""
        v = jnp.asarray(value)
        return (v >= 0) & (v < self.n)

    def cast(self, value: Any) -> jax.Array:
        """``value`` as int32."""
        return jnp.asarray(value, jnp.int32)

    def zeros(self) -> jax.Array:
        """An int32 scalar 0 (a valid placeholder value)."""
        return jnp.zeros((), jnp.int32)


def _bound(value: Any, shape: tuple, label: str) -> tuple | None:
    if value is None:
        return None
    try:
        b = np.broadcast_to(np.asarray(value, np.float64), shape)
    except ValueError:
        raise ValueError(f"Box: {label} of shape {np.shape(value)} does not broadcast to the "
                         f"box's shape {shape}") from None
    if np.any(np.isnan(b)):
        raise ValueError(f"Box: {label} holds NaN")
    return tuple(b.ravel().tolist())


@dataclasses.dataclass(frozen=True)
class Box:
    """Float arrays of a fixed shape, optionally bounded (continuous actions).

    Attributes:
      shape: tuple of ints (``()`` for a scalar).
      dtype: a floating dtype, default float32.
      low, high: ``None`` (unbounded) or a scalar or array broadcastable to
        ``shape``; stored flattened as tuples of floats (hashable). Read them as
        arrays with :attr:`low_array` / :attr:`high_array`.
    """

    shape: tuple
    dtype: Any = jnp.float32
    low: Any = None
    high: Any = None

    def __post_init__(self):
        shape = (self.shape,) if isinstance(self.shape, (int, np.integer)) else self.shape
        try:
            shape = tuple(int(d) for d in shape)
        except TypeError:
            raise ValueError(f"Box: shape must be a tuple of ints, got {self.shape!r}") from None
        if any(d < 0 for d in shape):
            raise ValueError(f"Box: shape must have non-negative sizes, got {shape}")
        dtype = jnp.dtype(self.dtype)
        if not jnp.issubdtype(dtype, jnp.floating):
            raise TypeError(f"Box: dtype must be a floating dtype (use Discrete for integers), "
                            f"got {dtype}")
        low, high = _bound(self.low, shape, "low"), _bound(self.high, shape, "high")
        if low is not None and high is not None and any(l > h for l, h in zip(low, high)):
            raise ValueError(f"Box: low must be <= high everywhere, got low={self.low} high={self.high}")
        object.__setattr__(self, "shape", shape)
        object.__setattr__(self, "dtype", dtype)
        object.__setattr__(self, "low", low)
        object.__setattr__(self, "high", high)

    @property
    def low_array(self) -> np.ndarray:
        """float64[shape]: the lower bound (``-inf`` where unbounded)."""
        if self.low is None:
            return np.full(self.shape, -np.inf)
        return np.asarray(self.low, np.float64).reshape(self.shape)

    @property
    def high_array(self) -> np.ndarray:
        """float64[shape]: the upper bound (``+inf`` where unbounded)."""
        if self.high is None:
            return np.full(self.shape, np.inf)
        return np.asarray(self.high, np.float64).reshape(self.shape)

    def _check_structure(self, shape: tuple, dtype: Any, name: str) -> None:
        if not jnp.issubdtype(dtype, jnp.floating):
            kind = " (continuous action)" if "action" in name else ""
            raise TypeError(f"{name} must be a float array of shape {self.shape}{kind}, "
                            f"got dtype {dtype}")
        k = len(self.shape)
        if len(shape) < k or tuple(shape[len(shape) - k:]) != self.shape:
            raise ValueError(f"{name} must be a float array of shape {self.shape} "
                             f"(optionally with leading batch axes), got shape {tuple(shape)}")

    def check(self, value: Any, name: str = "action") -> None:
        """Raise on a ``value`` that is not a float array of ``shape`` (leading
        batch axes allowed), or, when concrete, holds NaN or lies outside
        ``[low, high]`` (the message names the first offending index and bound).
        The shape and dtype are checked on traced values too (they are static)."""
        if not is_concrete(value):
            self._check_structure(value.shape, value.dtype, name)
            return
        a = np.asarray(value)
        self._check_structure(a.shape, a.dtype, name)
        if np.any(np.isnan(a)):
            idx = tuple(np.argwhere(np.atleast_1d(np.isnan(a)))[0].tolist()) if a.ndim else ()
            raise ValueError(f"{name} holds NaN{_index_text(idx)}: expected a number in the box")
        for arr, op, what in ((self.low_array, np.less, "below low"),
                              (self.high_array, np.greater, "above high")):
            bad = op(a, arr)
            if np.any(bad):
                idx = tuple(np.argwhere(np.atleast_1d(bad))[0].tolist()) if a.ndim else ()
                bound = np.broadcast_to(arr, a.shape)[idx]
                raise ValueError(f"{name}{list(idx) if idx else ''} = {float(a[idx]):.6g} is "
                                 f"{what} = {float(bound):.6g}: expected values in "
                                 f"[low, high] of {self}")

    def contains(self, value: Any) -> jax.Array:
        """bool array over the leading (batch) axes, traceable: every entry is
        within ``[low, high]`` and not NaN."""
        v = jnp.asarray(value)
        ok = (v >= jnp.asarray(self.low_array, v.dtype)) & (v <= jnp.asarray(self.high_array, v.dtype))
        axes = tuple(range(v.ndim - len(self.shape), v.ndim))
        return jnp.all(ok, axis=axes)

    def cast(self, value: Any) -> jax.Array:
        """``value`` as an array of the spec's dtype."""
        return jnp.asarray(value, self.dtype)

    def zeros(self) -> jax.Array:
        """An array of zeros of the spec's shape and dtype, clipped into the box
        (a valid placeholder value)."""
        z = np.clip(np.zeros(self.shape), self.low_array, self.high_array)
        return jnp.asarray(z, self.dtype)


Spec = Discrete | Box


def get_action_spec(model: Any) -> Spec:
    """``model.action_spec`` when the model has one, else ``Discrete(model.num_actions)``
    (duck-typed models that only define ``num_actions``)."""
    spec = getattr(model, "action_spec", None)
    if spec is not None:
        return spec
    n = getattr(model, "num_actions", None)
    if n is None:
        raise TypeError(f"{type(model).__name__} has neither action_spec nor num_actions")
    return Discrete(int(n))


def get_observation_spec(model: Any) -> Any:
    """``model.observation_spec`` when present, else the ``jax.eval_shape`` of one
    ``model.step`` from ``init_state`` (a pytree of ``jax.ShapeDtypeStruct``)."""
    spec = getattr(model, "observation_spec", None)
    if spec is not None:
        return spec
    return observation_shapes(model, use_step=True)


def observation_shapes(model: Any, use_step: bool = False) -> Any:
    """The shapes and dtypes of an observation (a pytree of ``jax.ShapeDtypeStruct``),
    from ``jax.eval_shape`` of ``observe(key, init_state(key), a)`` (or of ``step``
    when ``use_step``), with ``a`` the action spec's placeholder value. Nothing runs:
    only shapes are traced."""
    a = get_action_spec(model).zeros()

    def one(m, key):
        s = m.init_state(key)
        if use_step:
            return m.step(key, s, a).observation
        return m.observe(key, s, a)

    return jax.eval_shape(one, model, jax.random.key(0))


def require_discrete(model: Any, planner_name: str) -> int:
    """The number of actions of a model with a ``Discrete`` action spec.

    Raises:
      TypeError: naming ``planner_name`` and the model's spec when its actions are
        continuous (``Box``): tree search branches on a finite action set.
    """
    spec = get_action_spec(model)
    if not isinstance(spec, Discrete):
        raise TypeError(f"{planner_name} needs a model with a finite action set (Discrete), but "
                        f"{type(model).__name__} has action_spec {spec}: tree search branches on "
                        "each action; discretise the actions or use a planner for continuous ones")
    return spec.n


def _normalise(spec: Any) -> Any:
    if isinstance(spec, (Discrete, Box)):
        return spec
    leaves, treedef = jax.tree_util.tree_flatten(spec)
    return treedef, tuple((tuple(s.shape), jnp.dtype(s.dtype)) for s in leaves)


def check_compatible(env_model: Any, agent_model: Any) -> None:
    """Raise ``ValueError`` when an agent's model and the environment's model
    disagree on the action spec or the observation spec (an agent with 2 actions
    against an environment with 3, observations of another shape).
    ``Discrete(n)`` observations match integer scalar observations of any count
    only when both sides say ``Discrete`` with the same ``n``."""
    a_env, a_agent = get_action_spec(env_model), get_action_spec(agent_model)
    if a_env != a_agent:
        raise ValueError(f"the agent's model has action_spec {a_agent} but the environment's "
                         f"has {a_env}: they must act in the same action space")
    o_env, o_agent = get_observation_spec(env_model), get_observation_spec(agent_model)
    if isinstance(o_env, Discrete) != isinstance(o_agent, Discrete):
        o_env = o_env if not isinstance(o_env, Discrete) else observation_shapes(env_model, True)
        o_agent = o_agent if not isinstance(o_agent, Discrete) else observation_shapes(agent_model, True)
    if _normalise(o_env) != _normalise(o_agent):
        raise ValueError(f"the agent's model has observation_spec {o_agent} but the environment's "
                         f"has {o_env}: the agent must read the environment's observations")
