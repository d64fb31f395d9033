"""Simple Light Dark: a discrete line, a light, and a continuous observation.

Source followed: ``SimpleLightDark`` of POMDPModels.jl (``src/SimpleLightDark.jl``,
the version with ``radius = 60`` that the POMCPOW paper, Sunberg & Kochenderfer,
ICAPS 2018, benchmarks on). Its constants are the defaults here:

* states: the integers ``-radius .. radius`` (``radius = 60``) plus one absorbing
  terminal state ``radius + 1``; a state outside ``[-radius, radius]`` is terminal;
* actions (``int32`` index, value): ``0: -10, 1: -1, 2: 0 (declare), 3: +1, 4: +10``
  (the file's ``ACTIONS = [-10, -1, 0, 1, 10]``); a move goes to
  ``clip(s + a, -radius, radius)``; action value 0 enters the terminal state;
* reward ``R(s, a)``: declaring (value 0) pays ``correct_r = +100`` at ``s == 0``
  and ``incorrect_r = -100`` elsewhere; every move costs 1;
* observation: ``o ~ N(s', (|s' - light_loc| + 0.0001)^2)`` with ``light_loc = 10``
  (``float32`` scalar), also in the terminal state;
* initial state: uniform over ``-radius // 2 .. radius // 2`` (``-30 .. 30``);
* γ = 0.95.

State: ``int32`` scalar. Observation: ``float32`` scalar.

``obs_key`` is the discretised observation of the same file's ``DSimpleLightDark``
(the paper's "POMCP on a discretised observation"): ``floor(o / obs_bin)`` with
``obs_bin = 1.0`` (static), clipped to ±2^30, so POMCP / PO-UCT branch on
unit-width bins.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from pomdpjax.models.protocol import POMDP, check_action, is_concrete
from pomdpjax.models.specs import Box
from pomdpjax.pytree import pytree_dataclass, static_field

__all__ = ["SimpleLightDark", "make_simple_lightdark", "ACTION_VALUES", "DECLARE"]

#: The move of each action index (the file's ``ACTIONS``); index 2 (value 0) declares.
ACTION_VALUES = np.array([-10, -1, 0, 1, 10], np.int32)
DECLARE = 2
_LOG_SQRT_2PI = float(0.5 * np.log(2 * np.pi))
_KEY_LIMIT = float(2 ** 30)


@pytree_dataclass
class SimpleLightDark(POMDP):
    """Simple Light Dark (see the module docstring).

    Attributes (leaves): light_loc (float32, 10), correct_r (100), incorrect_r
    (-100), step_cost (1), min_std (0.0001). Static: radius (int, 60), discount
    (0.95), obs_bin (float, 1.0: the width of an ``obs_key`` bin).
    """

    light_loc: jax.Array
    correct_r: jax.Array
    incorrect_r: jax.Array
    step_cost: jax.Array
    min_std: jax.Array
    radius: int = static_field(default=60)
    discount: float = static_field(default=0.95)
    obs_bin: float = static_field(default=1.0)

    num_actions = 5

    @property
    def observation_spec(self) -> Box:
        """``Box((), float32)``: an unbounded scalar."""
        return Box((), jnp.float32)

    @property
    def terminal_state(self) -> int:
        """The absorbing state ``radius + 1``."""
        return self.radius + 1

    def obs_std(self, next_state: jax.Array) -> jax.Array:
        """float32: ``|s' - light_loc| + min_std``."""
        return jnp.abs(jnp.asarray(next_state, jnp.float32) - self.light_loc) + self.min_std

    # ----- generative interface --------------------------------------------------
    def init_state(self, key: jax.Array) -> jax.Array:
        h = self.radius // 2
        return jax.random.randint(key, (), -h, h + 1, dtype=jnp.int32)

    def transition(self, key: jax.Array, state: jax.Array, action: jax.Array) -> jax.Array:
        """Deterministic (``key`` unused); a terminal state stays put."""
        del key
        check_action(action, self.num_actions)
        a = jnp.asarray(action, jnp.int32)
        s = jnp.asarray(state, jnp.int32)
        moved = jnp.clip(s + jnp.asarray(ACTION_VALUES)[a], -self.radius, self.radius)
        nxt = jnp.where(a == DECLARE, self.terminal_state, moved)
        return jnp.where(self.is_terminal(s), s, nxt).astype(jnp.int32)

    def observe(self, key: jax.Array, next_state: jax.Array, action: jax.Array) -> jax.Array:
        mean = jnp.asarray(next_state, jnp.float32)
        return (mean + self.obs_std(next_state) * jax.random.normal(key, (), jnp.float32)
                ).astype(jnp.float32)

    def reward(self, state: jax.Array, action: jax.Array, next_state: jax.Array) -> jax.Array:
        """``R(s, a)``: +correct_r / incorrect_r on declaring at / off 0, else
        ``-step_cost``; 0 from the terminal state."""
        del next_state
        check_action(action, self.num_actions)
        a = jnp.asarray(action, jnp.int32)
        s = jnp.asarray(state, jnp.int32)
        r = jnp.where(a == DECLARE, jnp.where(s == 0, self.correct_r, self.incorrect_r),
                      -self.step_cost)
        return jnp.where(self.is_terminal(s), 0.0, r).astype(jnp.float32)

    def is_terminal(self, state: jax.Array) -> jax.Array:
        s = jnp.asarray(state, jnp.int32)
        return (s < -self.radius) | (s > self.radius)

    def step(self, key, state, action):
        check_action(action, self.num_actions)
        return super().step(key, state, action)

    def obs_key(self, observation: jax.Array) -> jax.Array:
        """int32 ``floor(o / obs_bin)`` (clipped to ±2^30)."""
        b = jnp.floor(jnp.asarray(observation, jnp.float32) / self.obs_bin)
        return jnp.clip(b, -_KEY_LIMIT, _KEY_LIMIT).astype(jnp.int32)

    # ----- explicit interface ------------------------------------------------------------
    def obs_log_prob(self, observation: jax.Array, next_state: jax.Array,
            action: jax.Array) -> jax.Array:
        """Gaussian log density of ``observation`` given ``next_state``."""
        sd = self.obs_std(next_state)
        z = (jnp.asarray(observation, jnp.float32) - jnp.asarray(next_state, jnp.float32)) / sd
        return (-0.5 * z * z - jnp.log(sd) - _LOG_SQRT_2PI).astype(jnp.float32)

    def transition_log_prob(self, next_state: jax.Array, state: jax.Array,
            action: jax.Array) -> jax.Array:
        nxt = self.transition(None, state, action)
        same = jnp.asarray(next_state, jnp.int32) == nxt
        return jnp.where(same, 0.0, -jnp.inf).astype(jnp.float32)

    def init_log_prob(self, state: jax.Array) -> jax.Array:
        h = self.radius // 2
        s = jnp.asarray(state, jnp.int32)
        return jnp.where((s >= -h) & (s <= h), -np.log(2 * h + 1), -jnp.inf).astype(jnp.float32)

    def enumerate_states(self) -> jax.Array:
        """int32[2 radius + 2]: ``-radius .. radius + 1`` (the last is terminal)."""
        return jnp.arange(-self.radius, self.radius + 2, dtype=jnp.int32)


def make_simple_lightdark(radius: int = 60, light_loc: float = 10.0, correct_r: float = 100.0,
                          incorrect_r: float = -100.0, step_cost: float = 1.0,
                          min_std: float = 1e-4, discount: float = 0.95,
                          obs_bin: float = 1.0) -> SimpleLightDark:
    """Build Simple Light Dark; the defaults are POMDPModels.jl's.

    Raises:
      ValueError: naming the argument: ``radius`` not a positive int, ``min_std``
        or ``obs_bin`` not > 0, ``discount`` outside (0, 1].
    """
    if isinstance(radius, bool) or not isinstance(radius, (int, np.integer)) or radius <= 0:
        raise ValueError(f"radius must be a positive int, got {radius!r}")
    if not float(obs_bin) > 0:
        raise ValueError(f"obs_bin must be > 0, got {obs_bin}")
    if is_concrete(min_std) and not np.all(np.asarray(min_std, np.float64) > 0):
        raise ValueError(f"min_std must be > 0, got {min_std}")
    if not 0.0 < float(discount) <= 1.0:
        raise ValueError(f"discount must be in (0, 1], got {discount}")
    f = lambda v: jnp.asarray(v, jnp.float32)  # noqa: E731
    return SimpleLightDark(f(light_loc), f(correct_r), f(incorrect_r), f(step_cost), f(min_std),
                           radius=int(radius), discount=float(discount), obs_bin=float(obs_bin))
