"""Alpha-vector policies: a piecewise-linear convex value function over beliefs.

An :class:`AlphaVectorPolicy` holds ``N`` vectors ``alphas[i] in R^S`` and the action
``actions[i]`` that starts the conditional plan each vector is the value of. Then

    V(b) = max_i alphas[i] . b,        pi(b) = actions[argmax_i alphas[i] . b].

Every offline solver in :mod:`pomdpjax.solvers` (exact value iteration, QMDP, the
fast informed bound, point-based value iteration) returns one, so they can all be

- evaluated by the episode runner through :meth:`AlphaVectorPolicy.as_planner`;
- used as a leaf value inside tree search through :meth:`AlphaVectorPolicy.value`
  (any ``probs -> value`` function is enough there);
- saved and loaded (``.npz`` always; SARSOP ``.policy`` files through
  ``pomdpjax.models.io.read_policy`` / ``write_policy`` when that module is present).

Beliefs given to the planner are read as probability vectors ``float32[S]``: a
:class:`~pomdpjax.beliefs.Histogram` directly (its ``probs``), and unweighted or
weighted particle sets over integer states as their empirical histograms, so the
policy also runs behind an environment's default particle belief.
"""
from __future__ import annotations

import os
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from pomdpjax.policies import Planner, belief_update
from pomdpjax.pytree import pytree_dataclass

__all__ = ["AlphaVectorPolicy", "alpha_policy", "belief_probs", "SolveClock"]


def belief_probs(belief: Any, num_states: int) -> jax.Array:
    """float32[S]: the belief as a probability vector over ``num_states`` states.

    Accepts a ``Histogram`` (``probs``), a ``WeightedParticles`` over integer states
    (``states`` int[N], ``log_weights`` float[N]) or a ``Particles`` set over integer
    states (``states`` int[N]), or a bare float array ``[S]``.

    Raises:
      TypeError: for a belief of another kind.
    """
    if isinstance(belief, (jax.Array, np.ndarray)):
        return jnp.asarray(belief, jnp.float32)
    probs = getattr(belief, "probs", None)
    if probs is not None:
        return jnp.asarray(probs, jnp.float32)
    states = getattr(belief, "states", None)
    if isinstance(states, (jax.Array, np.ndarray)) and jnp.issubdtype(states.dtype, jnp.integer) \
            and states.ndim == 1:
        lw = getattr(belief, "log_weights", None)
        w = jnp.ones(states.shape, jnp.float32) if lw is None else jnp.exp(lw - jnp.max(lw))
        hist = jnp.zeros((num_states,), jnp.float32).at[states].add(w)
        return hist / jnp.sum(hist)
    raise TypeError(
        f"an alpha-vector policy needs a belief over enumerated states (a Histogram, or "
        f"particles over integer states); got {type(belief).__name__}")


@pytree_dataclass
class AlphaVectorPolicy:
    """A set of alpha vectors and their actions.

    Attributes:
      alphas: float32[N, S], ``alphas[i, s]`` the value of plan ``i`` from state ``s``.
      actions: int32[N], the first action of plan ``i``.
    """

    alphas: jax.Array
    actions: jax.Array

    @classmethod
    def create(cls, alphas: Any, actions: Any, num_actions: int | None = None) -> "AlphaVectorPolicy":
        """Validated constructor.

        Args:
          alphas: [N, S] finite values, N >= 1.
          actions: [N] integers in ``[0, num_actions)`` (checked when given).

        Raises:
          ValueError: naming the argument and the offending index.
        """
        a = np.asarray(alphas, dtype=np.float64)
        u = np.asarray(actions)
        if a.ndim != 2 or a.shape[0] < 1 or a.shape[1] < 1:
            raise ValueError(f"alphas must have shape [N>=1, S>=1], got {a.shape}")
        if u.shape != (a.shape[0],):
            raise ValueError(f"actions must have shape [N={a.shape[0]}], got {u.shape}")
        if not np.all(np.isfinite(a)):
            i, s = np.argwhere(~np.isfinite(a))[0]
            raise ValueError(f"alphas[{i}, {s}] is {a[i, s]}: expected a finite value")
        if not np.issubdtype(u.dtype, np.integer):
            raise ValueError(f"actions must be integers, got dtype {u.dtype}")
        if num_actions is not None:
            bad = (u < 0) | (u >= num_actions)
            if np.any(bad):
                i = int(np.argwhere(bad)[0, 0])
                raise ValueError(f"actions[{i}]={int(u[i])} is out of range: expected an integer "
                                 f"in [0, {num_actions})")
        return cls(jnp.asarray(a, jnp.float32), jnp.asarray(u, jnp.int32))

    @property
    def num_vectors(self) -> int:
        return self.alphas.shape[0]

    @property
    def num_states(self) -> int:
        return self.alphas.shape[1]

    def values(self, probs: jax.Array) -> jax.Array:
        """float32[..., N]: every vector's value ``alphas[i] . b`` for probs [..., S]."""
        return jnp.asarray(probs, jnp.float32) @ self.alphas.T

    def value(self, probs: jax.Array) -> jax.Array:
        """float32[...]: ``V(b) = max_i alphas[i] . b`` for probs float32[..., S]."""
        return jnp.max(self.values(probs), axis=-1)

    def best(self, probs: jax.Array) -> jax.Array:
        """int32[...]: index of the maximising vector."""
        return jnp.argmax(self.values(probs), axis=-1).astype(jnp.int32)

    def action(self, probs: jax.Array) -> jax.Array:
        """int32[...]: ``pi(b)``, the action of the maximising vector."""
        return self.actions[self.best(probs)]

    def as_planner(self, name: str = "alpha") -> Planner:
        """A stateless :class:`~pomdpjax.policies.Planner` acting greedily on ``V``.

        ``plan`` reads the belief's probability vector (see :func:`belief_probs`),
        returns ``action(b)`` and records ``info["value"] = V(b)``; ``update`` is the
        belief's own update.
        """
        policy = self

        def init(key, model, belief):
            del key, model
            if belief_probs(belief, policy.num_states).shape != (policy.num_states,):
                raise ValueError(f"belief has {belief_probs(belief, policy.num_states).shape[0]} "
                                 f"states, the policy's alphas have S={policy.num_states}")
            return ()

        def plan(key, model, belief, state):
            del key, model
            b = belief_probs(belief, policy.num_states)
            vals = policy.values(b)
            i = jnp.argmax(vals)
            return policy.actions[i], state, {"value": vals[i]}

        return Planner(init, plan, belief_update, name)

    # ----- persistence ------------------------------------------------------
    def save(self, path: str | os.PathLike) -> None:
        """Write to ``path``: ``.npz`` (arrays ``alphas``, ``actions``) or a SARSOP
        ``.policy`` file (needs ``pomdpjax.models.io.write_policy``)."""
        path = os.fspath(path)
        if path.endswith(".policy"):
            io = _policy_io("write_policy")
            io.write_policy(path, np.asarray(self.alphas), np.asarray(self.actions))
            return
        with open(path, "wb") as f:  # a file object keeps numpy from appending ".npz"
            np.savez(f, alphas=np.asarray(self.alphas), actions=np.asarray(self.actions))

    @classmethod
    def load(cls, path: str | os.PathLike, num_actions: int | None = None) -> "AlphaVectorPolicy":
        """Read a policy written by :meth:`save` (``.npz``) or a SARSOP ``.policy``."""
        path = os.fspath(path)
        if not os.path.exists(path):
            raise FileNotFoundError(f"policy file not found: {path}")
        if path.endswith(".policy"):
            io = _policy_io("read_policy")
            got = io.read_policy(path)
            if isinstance(got, AlphaVectorPolicy):
                return got
            if hasattr(got, "alphas") and hasattr(got, "actions"):
                return cls.create(got.alphas, got.actions, num_actions)
            alphas, actions = got[0], got[1]
            return cls.create(alphas, actions, num_actions)
        with np.load(path) as z:
            if "alphas" not in z or "actions" not in z:
                raise ValueError(f"{path}: expected arrays 'alphas' and 'actions', found {sorted(z.files)}")
            return cls.create(z["alphas"], z["actions"], num_actions)


def _policy_io(fn: str):
    try:
        from pomdpjax.models import io
    except ImportError as e:  # pragma: no cover - depends on the readers being installed
        raise RuntimeError(f"SARSOP .policy files need pomdpjax.models.io ({e}); use .npz") from e
    if not hasattr(io, fn):
        raise RuntimeError(f"pomdpjax.models.io has no {fn}; use .npz")
    return io


def alpha_policy(alphas: Any, actions: Any, num_actions: int | None = None) -> AlphaVectorPolicy:
    """Shorthand for :meth:`AlphaVectorPolicy.create`."""
    return AlphaVectorPolicy.create(alphas, actions, num_actions)


# ----- shared by the offline solvers ------------------------------------------------
import dataclasses  # noqa: E402


@dataclasses.dataclass(frozen=True)
class OfflineResult:
    """What an offline solver returns.

    Attributes:
      policy: the :class:`AlphaVectorPolicy` to act with (for QMDP / FIB the ``A``
        Q-vectors, for value iteration and PBVI the lower-bound vectors).
      lower: a lower bound on the optimal value at ``model.b0`` (``None`` when the
        method gives none).
      upper: an upper bound on it (``None`` when the method gives none).
      value: the policy's value function at ``b0`` (``policy.value(b0)``).
      wall_s: wall seconds of the call, compilation included.
      iterations: backups / sweeps performed.
      history: ``(seconds, lower, upper)`` after each iteration, in wall seconds
        from the start (``nan`` where a bound is unknown; PBVI also adds one
        after each trajectory backup that raised the lower bound).
      info: solver-specific extras (belief-set size, number of vectors, ...);
        every offline solver gives ``compile_s``, the seconds of ``wall_s``
        spent compiling (:class:`SolveClock`). A solver's ``time_limit``
        counts ``wall_s - compile_s``.
    """

    policy: AlphaVectorPolicy
    lower: float | None
    upper: float | None
    value: float
    wall_s: float
    iterations: int
    history: tuple = ()
    info: dict = dataclasses.field(default_factory=dict)

    def summary(self) -> dict:
        """JSON-ready summary (no arrays)."""
        return {"lower": self.lower, "upper": self.upper, "value": self.value,
                "wall_s": self.wall_s, "iterations": self.iterations,
                "num_vectors": int(self.policy.num_vectors), **self.info}


def linear_model(model: Any) -> Any:
    """The model's linear-algebra interface (dense ``TabularPOMDP`` or sparse).

    A model that provides ``expected_reward``, ``predict``, ``expect_next`` and ``O``
    is returned as is; otherwise ``model.as_tabular()`` is used, or
    ``model.as_sparse_tabular()`` (successor lists, no ``S x S`` array) where
    ``as_tabular`` refuses the model's size with a ``ValueError``, as
    RockSample's does past 2,048 states.

    Raises:
      TypeError: when the model has neither.
    """
    needed = ("expected_reward", "predict", "expect_next", "O", "b0")
    if all(hasattr(model, n) for n in needed):
        return model
    if hasattr(model, "as_tabular"):
        try:
            tab = model.as_tabular()
        except ValueError:
            if not hasattr(model, "as_sparse_tabular"):
                raise
            tab = model.as_sparse_tabular()
        except NotImplementedError as e:
            raise TypeError(f"offline solvers need an enumerable model; "
                            f"{type(model).__name__}.as_tabular() failed: {e}") from e
        if all(hasattr(tab, n) for n in needed):
            return tab
    raise TypeError(f"offline solvers need a tabular model (expected_reward, predict, "
                    f"expect_next, O, b0); got {type(model).__name__}")


def terminal_mask(model: Any) -> jax.Array:
    """bool[S]: the model's terminal states (all False when it declares none)."""
    t = getattr(model, "terminal", None)
    if t is None:
        return jnp.zeros((model.num_states,), bool)
    return jnp.asarray(t, bool)


def masked_reward(model: Any) -> jax.Array:
    """float32[A, S]: expected immediate rewards, zero at terminal states.

    The episode runner stops at a terminal state (no further reward), so every
    offline value function here is zero there; for models without terminal states
    this is just ``model.expected_reward()``.
    """
    r = jnp.asarray(model.expected_reward(), jnp.float32)
    return jnp.where(terminal_mask(model)[None, :], 0.0, r)


def check_discount(model: Any, solver: str) -> float:
    g = float(model.discount)
    if not 0.0 < g < 1.0:
        raise ValueError(f"{solver} needs a discount in (0, 1) for an infinite horizon, got {g}")
    return g


def check_time_limit(time_limit: Any, name: str = "time_limit") -> float | None:
    """``None`` or a positive finite float; anything else is a ``ValueError``."""
    if time_limit is None:
        return None
    try:
        t = float(time_limit)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a positive number of seconds, got {time_limit!r}")
    if not np.isfinite(t) or t <= 0:
        raise ValueError(f"{name} must be a positive number of seconds, got {time_limit!r}")
    return t


# ----- a solver's clock: compilation counted apart --------------------------------
import threading  # noqa: E402
import time  # noqa: E402

#: ``jax.monitoring`` events whose time spans are compilation: tracing a function,
#: lowering it, and XLA's compilation (or a compilation-cache read).
COMPILE_EVENTS = ("/jax/core/compile/jaxpr_trace_duration",
                  "/jax/core/compile/jaxpr_to_mlir_module_duration",
                  "/jax/core/compile/backend_compile_duration")

_SPANS: list = []              # (start, end) in time.time() seconds, while a clock runs
_LOCK = threading.Lock()
_STATE = {"listening": False, "clocks": 0}


def _on_span(event: str, start: float, end: float, **_: Any) -> None:
    if _STATE["clocks"] and event in COMPILE_EVENTS:
        with _LOCK:
            _SPANS.append((float(start), float(end)))


class SolveClock:
    """A solver run's clock: wall seconds since it started, and how many of them
    were spent compiling (tracing, lowering and XLA compilation, from JAX's
    ``jax.monitoring`` time spans; nested spans, as a function traced inside
    another, count once).

    The offline solvers measure their time limits with :meth:`elapsed`, the
    wall time less the compilation, so a limit buys the same work on a first
    call as on a warm one, and report :meth:`compile_s` as
    ``info["compile_s"]``. The first clock registers one listener with
    ``jax.monitoring`` (for the rest of the process; it records spans only while
    a clock runs, and importing the package registers nothing). Compilations
    in other threads during the run count too.

    Use as a context manager (``with SolveClock() as clock: ...``) or call
    :meth:`close` at the end.
    """

    def __init__(self) -> None:
        with _LOCK:
            if not _STATE["listening"]:
                jax.monitoring.register_event_time_span_listener(_on_span)
                _STATE["listening"] = True
            _STATE["clocks"] += 1
            self._first = len(_SPANS)
        self._open = True
        self._t0 = time.perf_counter()
        self._w0 = time.time()
        self._seen = 0
        self._compile = 0.0

    def __enter__(self) -> "SolveClock":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def wall(self) -> float:
        """Wall seconds since the clock started."""
        return time.perf_counter() - self._t0

    def compile_s(self) -> float:
        """Seconds since the clock started spent compiling (the union of the
        compilation spans, each clipped to the clock's start; after
        :meth:`close`, as it was then)."""
        if not self._open:
            return self._compile
        with _LOCK:
            spans = _SPANS[self._first:]
        if len(spans) != self._seen:
            total, reach = 0.0, self._w0
            for s, e in sorted(spans):
                s = max(s, reach)
                if e > s:
                    total += e - s
                    reach = e
            self._seen, self._compile = len(spans), total
        return self._compile

    def elapsed(self) -> float:
        """Wall seconds since the clock started, less those spent compiling:
        what a solver's ``time_limit`` counts."""
        return max(0.0, self.wall() - self.compile_s())

    def close(self) -> None:
        """Stops the clock's recording (its readings stay as they were)."""
        if not self._open:
            return
        self.compile_s()
        self._open = False
        with _LOCK:
            _STATE["clocks"] -= 1
            if _STATE["clocks"] == 0:
                _SPANS.clear()
