"""The model protocol: a POMDP as pure functions over pytrees of arrays.

A model is a frozen pytree dataclass (see :mod:`pomdpjax.pytree`). Its numeric
parameters are leaves, so ``jax.vmap`` over a batch of models works (domain
randomisation, sensitivity studies) and ``jax.grad`` flows through the parts whose
maths is differentiable. Sizes and flags are static.

Required (generative) interface, the paper's T, O and R::

    init_state(key)                     -> state            # a draw from the initial distribution
    transition(key, state, action)      -> next_state       # s' ~ T(. | s, a)
    observe(key, next_state, action)    -> observation      # o  ~ O(. | s', a)
    reward(state, action, next_state)   -> float32 scalar   # R(s, a, s')
    is_terminal(state)                  -> bool scalar
    num_actions                         (static int; a model with continuous
                                         actions defines action_spec instead)
    discount                            (static float in (0, 1])

Specs (:mod:`pomdpjax.models.specs`)::

    action_spec        -> Discrete(num_actions) by default, or Box(shape, dtype, low, high)
    observation_spec   -> jax.eval_shape of observe by default (Discrete(num_obs) for
                          finite models)

Optional (explicit) interface, used by exact and weighted belief updates and by
offline solvers::

    legal_actions(state)                   -> bool[num_actions]
    transition_log_prob(next_state, state, action) -> float32
    obs_log_prob(observation, next_state, action)  -> float32
    init_log_prob(state)                   -> float32
    obs_key(observation)                   -> int32  (tree search branches on it)
    enumerate_states()                     -> stacked pytree, leading axis S
    as_tabular()                           -> TabularPOMDP

``step(key, state, action) -> Step`` (the paper's blackbox G) is derived from the
parts; a :class:`~pomdpjax.models.base.BlackboxPOMDP` gives it directly when only
a simulator exists. Planners and the episode runner only call ``step``,
``init_state``, ``is_terminal``, ``legal_actions`` and ``obs_key``, so they work on
blackbox models.

Actions of a ``Discrete`` model are ``int32`` scalars in ``[0, num_actions)``;
those of a ``Box`` model float arrays of the box's shape. States and observations
are any pytrees of arrays; a factored (object-oriented) state is a pytree whose
leaves carry a leading object axis.

Validation: constructing a model (every pytree dataclass subclass of
:class:`POMDP`) checks its static fields (``discount`` in (0, 1], a positive
``num_actions``) and, through :meth:`POMDP.check_arrays`, the shapes of leaves
that are concrete arrays (leading batch axes allowed, so a stacked batch of models
is a valid model). Leaves that are tracers (the dataclass rebuilt inside ``jit`` /
``vmap``) or placeholders (``None``, ints of an ``in_axes`` tree) are not checked,
so unflattening never fails. Eager entry points (``step``, ``transition``, belief
updates) range-check concrete actions, states and observations; inside ``jit``
nothing is checked (an out-of-range index is clamped by JAX's gather:
:meth:`~pomdpjax.models.specs.Discrete.contains` is the traceable test).
"""
from __future__ import annotations

import dataclasses
import functools
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from pomdpjax import sampling
from pomdpjax.models.specs import Box, Discrete, is_concrete, observation_shapes

PRNGKey = jax.Array
State = Any
Observation = Any
Action = jax.Array

__all__ = [
    "Step",
    "POMDP",
    "check_action",
    "check_index",
    "check_model_action",
    "model_action_spec",
    "cast_action",
    "check_observation",
    "check_discount",
    "check_shapes",
    "is_concrete",
    "check_key",
    "ContinuousActionsError",
]


class Step(NamedTuple):
    """One draw of the blackbox generative model G(s, a).

    Attributes:
      next_state: the successor state pytree.
      observation: the observation pytree emitted on entering ``next_state``.
      reward: float32 scalar ``R(s, a, s')``.
      done: bool scalar, ``is_terminal(next_state)``.
    """

    next_state: State
    observation: Observation
    reward: jax.Array
    done: jax.Array


class ContinuousActionsError(AttributeError):
    """``num_actions`` asked of a model whose actions are continuous (``Box``)."""


def check_action(action: Any, spec: Any, name: str = "action") -> None:
    """Check a concrete ``action`` against ``spec``: a :class:`Discrete` /
    :class:`Box` spec, or an int ``num_actions`` (``Discrete(num_actions)``).

    Raises ``TypeError`` (an integer spec given a float, a box given integers),
    ``ValueError`` (out of range: ``action=3 is out of range: expected an integer
    in [0, 3)``; outside the box). Traced actions cannot be checked without a host
    sync and are left alone (a box's static shape and dtype excepted); every eager
    entry point (``step``, belief updates, ``Environment.step``) calls this.
    """
    if not isinstance(spec, (Discrete, Box)):
        spec = Discrete(int(spec))
    spec.check(action, name)


def model_action_spec(model: Any) -> Discrete | Box | None:
    """The model's action spec (``action_spec``, else ``Discrete(num_actions)``), or
    ``None`` for a duck-typed model that declares neither."""
    spec = getattr(model, "action_spec", None)
    if isinstance(spec, (Discrete, Box)):
        return spec
    n = getattr(model, "num_actions", None)
    if isinstance(n, (int, np.integer)) and not isinstance(n, bool) and n > 0:
        return Discrete(int(n))
    return None


def check_model_action(model: Any, action: Any, name: str = "action") -> None:
    """:func:`check_action` against the model's action spec (nothing when the model
    declares none); for eager entry points such as belief updates."""
    spec = model_action_spec(model)
    if spec is not None:
        spec.check(action, name)


def cast_action(model: Any, action: Any) -> jax.Array:
    """``action`` in the dtype of the model's action spec (int32 without a spec)."""
    spec = model_action_spec(model)
    return spec.cast(action) if spec is not None else jnp.asarray(action, jnp.int32)


def check_index(value: Any, n: int, name: str) -> None:
    """Raise when a concrete ``value`` (an index, e.g. a tabular state) is not an
    integer in ``[0, n)``; the message names ``name`` and the range."""
    Discrete(int(n)).check(value, name)


def _declared_observation_spec(model: Any) -> Any:
    """The model's observation spec when it is cheap to know (a finite count or a
    spec the class declares itself), else ``None``."""
    n = getattr(model, "num_obs", None)
    if isinstance(n, (int, np.integer)) and not isinstance(n, bool) and n > 0:
        return Discrete(int(n))
    own = getattr(type(model), "observation_spec", None)
    if own is not None and own is not POMDP.observation_spec:
        spec = model.observation_spec
        if isinstance(spec, (Discrete, Box)):
            return spec
    return None


def check_observation(observation: Any, model: Any, name: str = "observation") -> None:
    """Check a concrete observation against the model's observation spec when it
    is known without tracing (``num_obs`` of a finite model, or a spec the model's
    class declares): an integer in ``[0, num_obs)``, a float array of the box's
    shape. Other observations are not checked."""
    spec = _declared_observation_spec(model)
    if spec is not None:
        spec.check(observation, name)


def check_discount(discount: Any, owner: str) -> None:
    """Raise ``ValueError`` unless a concrete ``discount`` is in (0, 1] (every
    entry, for a batch of models). Tracers and placeholders are skipped."""
    if discount is None or not is_concrete(discount) or isinstance(discount, bool):
        return
    if isinstance(discount, (int, float, np.number)):
        d = np.asarray(float(discount))
    elif isinstance(discount, (np.ndarray, jax.Array)) and np.issubdtype(discount.dtype, np.number):
        d = np.asarray(discount, np.float64)
    else:
        return
    bad = ~((d > 0.0) & (d <= 1.0))
    if np.any(bad):
        v = d[tuple(np.argwhere(np.atleast_1d(bad))[0])] if d.ndim else d
        raise ValueError(f"{owner}: discount must be in (0, 1], got {float(v):g}")


def _shape_of(x: Any) -> tuple | None:
    """The shape of a concrete array leaf, else ``None`` (tracers, placeholders)."""
    if isinstance(x, np.ndarray) or (isinstance(x, jax.Array) and is_concrete(x)):
        return tuple(x.shape)
    return None


def check_shapes(owner: str, arrays: dict[str, tuple[Any, tuple]], known: dict | None = None) -> dict:
    """Check concrete array leaves against symbolic shapes.

    Args:
      owner: the class name for messages.
      arrays: ``{name: (value, dims)}`` where ``dims`` is a tuple of ints or
        symbol strings (``("A", "S", "S")``); a symbol takes the size of its first
        occurrence. Leading axes beyond ``dims`` form a batch shape that every
        checked array must share (a stacked batch of models).
      known: optional pre-bound symbols.

    Returns:
      The bound symbols. Values that are not concrete arrays are skipped.

    Raises:
      ValueError: ``LinearGaussianPOMDP: C must have shape [m, d=2], got (3, 4)``;
        a symbolic axis of size 0 (a model needs at least one action, state, ...).
    """
    sizes = dict(known or {})
    batch = None
    for name, (value, dims) in arrays.items():
        shape = _shape_of(value)
        if shape is None:
            continue
        k = len(dims)
        ok = len(shape) >= k
        bound = dict(sizes)
        if ok:
            lead, tail = shape[:len(shape) - k], shape[len(shape) - k:]
            ok = batch is None or lead == batch
            for d, n in zip(dims, tail):
                want = bound.setdefault(d, n) if isinstance(d, str) else d
                ok = ok and want == n
        if ok:
            empty = [d for d, n in zip(dims, shape[len(shape) - k:]) if isinstance(d, str) and n == 0]
            if empty:
                raise ValueError(f"{owner}: {name} has an empty axis {empty[0]} (shape {shape}): "
                                 "expected at least one entry")
            sizes = bound
        else:
            text = ", ".join(f"{d}={sizes[d]}" if isinstance(d, str) and d in sizes else str(d)
                             for d in dims)
            extra = f" (after the batch axes {batch})" if batch else ""
            raise ValueError(f"{owner}: {name} must have shape [{text}]{extra}, got {shape}")
        batch = lead
    return sizes


def check_key(key: Any, name: str = "key") -> None:
    """Raise ``TypeError`` unless ``key`` is a JAX PRNG key (typed, or raw uint32[2])."""
    if not hasattr(key, "dtype"):
        raise TypeError(f"{name} must be a jax.random key (jax.random.key(seed)), got {type(key).__name__}")
    if jnp.issubdtype(key.dtype, jax.dtypes.prng_key):
        if key.ndim != 0:
            raise ValueError(f"{name} must be a single key, got a key array of shape {key.shape}")
        return
    if key.shape != (2,) or key.dtype != jnp.uint32:
        raise TypeError(f"{name} must be a jax.random key (jax.random.key(seed) or "
                        f"PRNGKey(seed)), got dtype {key.dtype} shape {key.shape}")


@functools.lru_cache(maxsize=None)
def _field_kinds(cls: type) -> tuple[frozenset, frozenset]:
    """(static field names, all field names) of a dataclass model class."""
    if not dataclasses.is_dataclass(cls):
        return frozenset(), frozenset()
    fields = dataclasses.fields(cls)
    return (frozenset(f.name for f in fields if f.metadata.get("static", False)),
            frozenset(f.name for f in fields))


class POMDP:
    """Base class of every model, with the protocol's defaults.

    Subclasses are pytree dataclasses that define at least ``num_actions`` (or
    ``action_spec``), ``discount``, ``init_state``, ``transition``, ``observe`` and
    ``reward``. Construction runs :meth:`__post_init__`'s checks (see the module
    docstring); a subclass adds its own shape checks in :meth:`check_arrays`.
    """

    num_actions: int
    discount: float

    def __post_init__(self) -> None:
        """Check ``discount`` and a ``num_actions`` field, then :meth:`check_arrays`."""
        static, fields = _field_kinds(type(self))
        name = type(self).__name__
        if "discount" in fields:
            check_discount(self.discount, name)
        if "num_actions" in static:
            n = self.num_actions
            if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n <= 0:
                raise ValueError(f"{name}: num_actions must be a positive int, got {n!r}")
        self.check_arrays()

    def check_arrays(self) -> None:
        """Shape checks on concrete array leaves (see :func:`check_shapes`); the
        default checks nothing. Must not fail on tracers or placeholder leaves."""

    # ----- specs ----------------------------------------------------------------
    @property
    def action_spec(self) -> Discrete | Box:
        """The actions the model accepts: ``Discrete(num_actions)`` by default."""
        return Discrete(self.num_actions)

    @property
    def observation_spec(self) -> Any:
        """The observations the model emits: by default the shapes and dtypes of
        ``observe(key, init_state(key), a)`` (a pytree of ``jax.ShapeDtypeStruct``,
        from ``jax.eval_shape``: nothing runs)."""
        return observation_shapes(self)

    # ----- required -----------------------------------------------------------
    def init_state(self, key: PRNGKey) -> State:
        raise NotImplementedError(f"{type(self).__name__} does not define init_state")

    def transition(self, key: PRNGKey, state: State, action: Action) -> State:
        raise NotImplementedError(f"{type(self).__name__} does not define transition")

    def observe(self, key: PRNGKey, next_state: State, action: Action) -> Observation:
        raise NotImplementedError(f"{type(self).__name__} does not define observe")

    def reward(self, state: State, action: Action, next_state: State) -> jax.Array:
        raise NotImplementedError(f"{type(self).__name__} does not define reward")

    def is_terminal(self, state: State) -> jax.Array:
        """bool scalar; default: no state is terminal."""
        del state
        return jnp.asarray(False)

    # ----- optional -----------------------------------------------------------
    def legal_actions(self, state: State) -> jax.Array:
        """bool[num_actions] mask of the actions allowed in ``state``; default all."""
        del state
        return jnp.ones((self.num_actions,), dtype=bool)

    def obs_key(self, observation: Observation) -> jax.Array:
        """An int32 key that identifies ``observation`` (for tree branching and
        rejection filtering). Default: the observation itself when it is an integer
        scalar."""
        obs = jnp.asarray(observation)
        if obs.ndim != 0 or not jnp.issubdtype(obs.dtype, jnp.integer):
            raise NotImplementedError(
                f"{type(self).__name__}.obs_key: observations of shape {obs.shape} and "
                f"dtype {obs.dtype} need an explicit obs_key(observation) -> int32"
            )
        return obs.astype(jnp.int32)

    def transition_log_prob(self, next_state: State, state: State, action: Action) -> jax.Array:
        raise NotImplementedError(
            f"{type(self).__name__} has no explicit transition_log_prob; use a "
            "sampling-based belief (Particles) or define it"
        )

    def obs_log_prob(self, observation: Observation, next_state: State, action: Action) -> jax.Array:
        raise NotImplementedError(
            f"{type(self).__name__} has no explicit obs_log_prob; use Particles "
            "(rejection by obs_key) or define it"
        )

    def init_log_prob(self, state: State) -> jax.Array:
        raise NotImplementedError(f"{type(self).__name__} has no explicit init_log_prob")

    def enumerate_states(self) -> State:
        raise NotImplementedError(f"{type(self).__name__} cannot enumerate its states")

    def as_tabular(self):
        raise NotImplementedError(f"{type(self).__name__} has no tabular export")

    # ----- derived ------------------------------------------------------------
    def step(self, key: PRNGKey, state: State, action: Action) -> Step:
        """The blackbox G: ``(s', o, r, done) ~ G(s, a)`` from T, O and R (the key
        split in two by :func:`pomdpjax.sampling.split_pair`). A concrete action
        is checked against :attr:`action_spec`."""
        check_action(action, self.action_spec)
        k_t, k_o = sampling.split_pair(key)
        next_state = self.transition(k_t, state, action)
        obs = self.observe(k_o, next_state, action)
        r = jnp.asarray(self.reward(state, action, next_state), jnp.float32)
        return Step(next_state, obs, r, jnp.asarray(self.is_terminal(next_state)))
