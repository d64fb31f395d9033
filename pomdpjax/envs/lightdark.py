"""LightDark (Platt, Tedrake, Kaelbling & Lozano-Pérez 2010), with discrete or continuous actions.

A point robot in the plane does not know where it is. It observes its position
through Gaussian noise whose variance grows with the distance from a light, the
vertical line ``x = light_x``::

    o = (x, y) + v,   v ~ N(0, var(x) I_2),   var(x) = noise_scale * (x - light_x)^2 + min_std^2

(Platt et al.'s ``w(x) = 1/2 (5 - x)^2 + const`` with ``noise_scale = 0.5``,
``light_x = 5``). So the standard deviation is ``sqrt(var(x))``: ``min_std`` on
the light, about ``0.71 |x - light_x|`` far from it.

Actions (``int32``): ``0 NORTH (+y), 1 SOUTH (-y), 2 EAST (+x), 3 WEST (-x)``
move by one unit, plus Gaussian motion noise of std ``transition_std`` per axis;
``4 STOP`` declares the goal reached and ends the episode: ``+goal_reward`` if the
robot is within ``goal_radius`` of ``goal``, ``-miss_penalty`` otherwise. Each move
costs ``step_cost``. γ = 0.95.

Continuous moves (``make_lightdark(continuous=True)``): an action is
``float32[3] = (dx, dy, stop)`` in the box ``[-max_move, max_move]^2 x [0, 1]``
(``action_spec``, a :class:`~pomdpjax.models.specs.Box`). ``stop >= 0.5`` is the
STOP action (no move, rewarded as above); otherwise the robot moves by ``(dx,
dy)`` (clipped to the box inside ``jit``; outside it is an error in eager calls)
plus the same motion noise, at a cost of ``step_cost * (dx² + dy²)`` (a unit move
costs ``step_cost``, as in the discrete variant). The transition, the reward and
the belief updates are differentiable in ``(dx, dy)``.

State: ``float32[3] = (x, y, stopped)`` with ``stopped`` in {0, 1}. A vector state
keeps :class:`pomdpjax.beliefs.Gaussian` (Kalman / EKF) usable: the model exposes
``transition_mean``, ``transition_cov`` (zero variance on the ``stopped``
coordinate, which evolves deterministically), ``obs_mean`` (``(x, y)``) and
``obs_cov``. The stop action still applies motion noise (the robot settles), so
every transition from a running state has the same covariance. A stopped state is
absorbing and exactly frozen.

Observations: ``float32[2]``. For tree search, ``obs_key`` discretises them on a
square grid of cells of side ``obs_cell`` (static, 1.0) over
``[-obs_bound, obs_bound)^2`` (static, 10.0; values outside are clipped to the
border cells): ``key = ix * m + iy`` with ``m = ceil(2 obs_bound / obs_cell)``.
"""
from __future__ import annotations

import math
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from pomdpjax.models.protocol import (POMDP, ContinuousActionsError, check_action, check_shapes,
                                      is_concrete)
from pomdpjax.models.specs import Box, Discrete
from pomdpjax.models.gaussian import mvn_log_prob
from pomdpjax.pytree import pytree_dataclass, static_field

__all__ = ["LightDark", "make_lightdark", "NORTH", "SOUTH", "EAST", "WEST", "STOP"]

NORTH, SOUTH, EAST, WEST, STOP = 0, 1, 2, 3, 4
ACTIONS = ("north", "south", "east", "west", "stop")
_DISP = np.array([[0, 1], [0, -1], [1, 0], [-1, 0], [0, 0]], dtype=np.float32)
_LOG_2PI = float(np.log(2 * np.pi))


@pytree_dataclass
class LightDark(POMDP):
    """LightDark (see the module docstring).

    Attributes (float32 leaves): light_x, goal [2], goal_radius, init_mean [2],
    init_cov [2, 2], transition_std, noise_scale, min_std, step_cost, goal_reward,
    miss_penalty. Static: discount, obs_cell, obs_bound, continuous (False: five
    discrete actions; True: ``(dx, dy, stop)`` moves, see the module docstring),
    max_move (the bound on ``|dx|`` and ``|dy|`` of a continuous move).
    """

    light_x: jax.Array
    goal: jax.Array
    goal_radius: jax.Array
    init_mean: jax.Array
    init_cov: jax.Array
    transition_std: jax.Array
    noise_scale: jax.Array
    min_std: jax.Array
    step_cost: jax.Array
    goal_reward: jax.Array
    miss_penalty: jax.Array
    discount: float = static_field(default=0.95)
    obs_cell: float = static_field(default=1.0)
    obs_bound: float = static_field(default=10.0)
    continuous: bool = static_field(default=False)
    max_move: float = static_field(default=1.0)

    def check_arrays(self) -> None:
        check_shapes("LightDark", {
            "goal": (self.goal, (2,)), "init_mean": (self.init_mean, (2,)),
            "init_cov": (self.init_cov, (2, 2))})
        if not (isinstance(self.max_move, (int, float)) and self.max_move > 0):
            raise ValueError(f"LightDark: max_move must be a number > 0, got {self.max_move!r}")

    @property
    def num_actions(self) -> int:
        """5 discrete actions; a continuous LightDark has none (see ``action_spec``)."""
        if self.continuous:
            raise ContinuousActionsError("LightDark with continuous moves has no num_actions; "
                                         "read action_spec")
        return 5

    @property
    def action_spec(self) -> Discrete | Box:
        """``Discrete(5)``, or ``Box((3,), float32, (-m, -m, 0), (m, m, 1))`` with
        ``m = max_move`` for continuous moves."""
        if not self.continuous:
            return Discrete(5)
        m = float(self.max_move)
        return Box((3,), jnp.float32, (-m, -m, 0.0), (m, m, 1.0))

    @property
    def observation_spec(self) -> Box:
        """``Box((2,), float32)``: a noisy position, unbounded."""
        return Box((2,), jnp.float32)

    def _move(self, action: jax.Array) -> tuple[jax.Array, jax.Array]:
        """(displacement float32[2], is-STOP bool) of an action of either kind."""
        if self.continuous:
            a = jnp.asarray(action, jnp.float32)
            stop = a[2] >= 0.5
            d = jnp.clip(a[:2], -self.max_move, self.max_move)
            return jnp.where(stop, 0.0, d), stop
        a = jnp.asarray(action, jnp.int32)
        return jnp.asarray(_DISP)[a], a == STOP

    @property
    def num_obs_keys(self) -> int:
        """Number of distinct ``obs_key`` values, ``m * m``."""
        m = math.ceil(2 * self.obs_bound / self.obs_cell)
        return m * m

    # ----- noise structure (the Gaussian belief's interface) ---------------------
    def obs_variance(self, x: jax.Array) -> jax.Array:
        """float32: per-axis observation variance at abscissa ``x``."""
        return self.noise_scale * (x - self.light_x) ** 2 + self.min_std ** 2

    def obs_std(self, x: jax.Array) -> jax.Array:
        """float32: per-axis observation standard deviation at abscissa ``x``."""
        return jnp.sqrt(self.obs_variance(x))

    def transition_mean(self, state: jax.Array, action: jax.Array) -> jax.Array:
        """float32[3]: ``(x, y) + displacement`` unless stopped; ``stopped' = 1`` after STOP."""
        disp, is_stop = self._move(action)
        stopped = state[2] > 0.5
        xy = state[:2] + jnp.where(stopped, 0.0, disp)
        flag = jnp.where(is_stop, jnp.ones_like(state[2]), state[2])
        return jnp.concatenate([xy, flag[None]]).astype(jnp.float32)

    def transition_cov(self, state: jax.Array, action: jax.Array) -> jax.Array:
        """float32[3, 3]: ``diag(q², q², 0)``, zero once stopped."""
        q2 = jnp.where(state[2] > 0.5, 0.0, self.transition_std ** 2)
        return jnp.diag(jnp.stack([q2, q2, jnp.zeros_like(q2)])).astype(jnp.float32)

    def obs_mean(self, state: jax.Array, action: jax.Array) -> jax.Array:
        """float32[2]: the position."""
        return state[:2]

    def obs_cov(self, state: jax.Array, action: jax.Array) -> jax.Array:
        """float32[2, 2]: ``var(x) I_2``."""
        return self.obs_variance(state[0]) * jnp.eye(2, dtype=jnp.float32)

    # ----- generative interface ------------------------------------------------------
    def init_state(self, key: jax.Array) -> jax.Array:
        xy = jax.random.multivariate_normal(key, self.init_mean, self.init_cov)
        return jnp.concatenate([xy, jnp.zeros((1,))]).astype(jnp.float32)

    def transition(self, key: jax.Array, state: jax.Array, action: jax.Array) -> jax.Array:
        check_action(action, self.action_spec)
        mean = self.transition_mean(state, action)
        q = jnp.where(state[2] > 0.5, 0.0, self.transition_std)
        noise = q * jax.random.normal(key, (2,), jnp.float32)
        return mean.at[:2].add(noise)

    def observe(self, key: jax.Array, next_state: jax.Array, action: jax.Array) -> jax.Array:
        return (next_state[:2] + self.obs_std(next_state[0])
                * jax.random.normal(key, (2,), jnp.float32)).astype(jnp.float32)

    def reward(self, state: jax.Array, action: jax.Array, next_state: jax.Array) -> jax.Array:
        """``-step_cost`` per move; STOP: ``+goal_reward`` within ``goal_radius`` of
        the goal (measured before the stop's settling noise), else ``-miss_penalty``;
        0 once stopped. A continuous move costs ``step_cost * (dx² + dy²)``."""
        del next_state
        check_action(action, self.action_spec)
        disp, is_stop = self._move(action)
        near = jnp.sum((state[:2] - self.goal) ** 2) <= self.goal_radius ** 2
        cost = self.step_cost * jnp.sum(disp ** 2) if self.continuous else self.step_cost
        r = jnp.where(is_stop, jnp.where(near, self.goal_reward, -self.miss_penalty), -cost)
        return jnp.where(state[2] > 0.5, 0.0, r).astype(jnp.float32)

    def is_terminal(self, state: jax.Array) -> jax.Array:
        return state[2] > 0.5

    def step(self, key, state, action):
        check_action(action, self.action_spec)
        return super().step(key, state, action)

    def obs_key(self, observation: jax.Array) -> jax.Array:
        """int32 grid cell of ``observation`` (see the module docstring)."""
        m = math.ceil(2 * self.obs_bound / self.obs_cell)
        ij = jnp.floor((jnp.asarray(observation, jnp.float32) + self.obs_bound) / self.obs_cell)
        ij = jnp.clip(ij, 0, m - 1).astype(jnp.int32)
        return (ij[0] * m + ij[1]).astype(jnp.int32)

    # ----- explicit interface ------------------------------------------------------------
    def init_log_prob(self, state: jax.Array) -> jax.Array:
        lp = mvn_log_prob(state[:2], self.init_mean, self.init_cov)
        return jnp.where(state[2] == 0.0, lp, -jnp.inf).astype(jnp.float32)

    def transition_log_prob(self, next_state: jax.Array, state: jax.Array, action: jax.Array) -> jax.Array:
        """Density over ``(x, y)`` times a point mass on ``stopped``; from a stopped
        state, a point mass on the state itself."""
        mean = self.transition_mean(state, action)
        q2 = self.transition_std ** 2
        d = next_state[:2] - mean[:2]
        lp = -0.5 * jnp.sum(d * d) / q2 - jnp.log(q2) - _LOG_2PI
        lp = jnp.where(next_state[2] == mean[2], lp, -jnp.inf)
        frozen = jnp.where(jnp.all(next_state == state), 0.0, -jnp.inf)
        return jnp.where(state[2] > 0.5, frozen, lp).astype(jnp.float32)

    def obs_log_prob(self, observation: jax.Array, next_state: jax.Array, action: jax.Array) -> jax.Array:
        var = self.obs_variance(next_state[0])
        d = jnp.asarray(observation, jnp.float32) - next_state[:2]
        return (-0.5 * jnp.sum(d * d) / var - jnp.log(var) - _LOG_2PI).astype(jnp.float32)


def make_lightdark(
    light_x: float = 5.0,
    goal: Sequence[float] = (0.0, 0.0),
    goal_radius: float = 1.0,
    init_mean: Sequence[float] = (2.0, 2.0),
    init_std: float = 1.0,
    transition_std: float = 0.1,
    noise_scale: float = 0.5,
    min_std: float = 0.05,
    step_cost: float = 1.0,
    goal_reward: float = 10.0,
    miss_penalty: float = 10.0,
    discount: float = 0.95,
    obs_cell: float = 1.0,
    obs_bound: float = 10.0,
    continuous: bool = False,
    max_move: float = 1.0,
) -> LightDark:
    """Build LightDark; defaults follow Platt et al. (light at x = 5, start belief
    N((2, 2), I), goal at the origin). ``continuous=True`` gives the
    continuous-move variant (actions ``(dx, dy, stop)``, ``|dx|, |dy| <=
    max_move``; see the module docstring).

    The numeric parameters (all but ``discount``, ``obs_cell``, ``obs_bound``,
    ``continuous`` and ``max_move``, which are static) may be traced, so a batch
    of models comes from ``jax.vmap(lambda x: make_lightdark(light_x=x))(xs)``;
    their range checks run on concrete values only.

    Raises:
      ValueError: naming the argument when a scale is not positive or a shape is wrong.
    """
    for name, v in (("obs_cell", obs_cell), ("obs_bound", obs_bound), ("max_move", max_move)):
        if not float(v) > 0:
            raise ValueError(f"{name} must be > 0, got {v}")
    for name, v, low in (("goal_radius", goal_radius, 0.0), ("init_std", init_std, 0.0),
                         ("transition_std", transition_std, 0.0), ("min_std", min_std, 0.0),
                         ("noise_scale", noise_scale, None)):
        if is_concrete(v):
            x = np.asarray(v, np.float64)
            if not (np.all(x > low) if low is not None else np.all(x >= 0)):
                raise ValueError(f"{name} must be {'> 0' if low is not None else '>= 0'}, got {v}")
    if not 0.0 < float(discount) <= 1.0:
        raise ValueError(f"discount must be in (0, 1], got {discount}")
    f = lambda v: jnp.asarray(v, jnp.float32)
    g, m0 = f(goal), f(init_mean)
    for name, v in (("goal", g), ("init_mean", m0)):
        if v.shape != (2,):
            raise ValueError(f"{name} must have shape [2] ((x, y)), got {v.shape}")
    return LightDark(
        light_x=f(light_x), goal=g, goal_radius=f(goal_radius), init_mean=m0,
        init_cov=jnp.eye(2, dtype=jnp.float32) * f(init_std) ** 2,
        transition_std=f(transition_std),
        noise_scale=f(noise_scale), min_std=f(min_std), step_cost=f(step_cost),
        goal_reward=f(goal_reward), miss_penalty=f(miss_penalty), discount=float(discount),
        obs_cell=float(obs_cell), obs_bound=float(obs_bound), continuous=bool(continuous),
        max_move=float(max_move))


def gaussian_belief(model: LightDark):
    """The initial :class:`~pomdpjax.beliefs.Gaussian` belief: ``N(init_mean, init_cov)``
    on ``(x, y)`` and a point mass at 0 on ``stopped``. Traceable (built from the
    model's leaves without host checks, so it works under ``jit`` / ``vmap``)."""
    from pomdpjax.beliefs import Gaussian

    mean = jnp.concatenate([model.init_mean, jnp.zeros((1,), jnp.float32)]).astype(jnp.float32)
    cov = jnp.zeros((3, 3), jnp.float32).at[:2, :2].set(model.init_cov)
    return Gaussian(mean, cov, jnp.zeros((), jnp.float32))
