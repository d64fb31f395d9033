"""Gradient-based planning through the Gaussian belief on continuous LightDark.

Two planners, both differentiating an expected cost through the extended Kalman
filter (:func:`pomdpjax.beliefs.gaussian.kalman_update`) with optax's Adam:

* **Open-loop plan** (:func:`optimize_plan`, :func:`open_loop_planner`): an action
  sequence ``u[T, 2]`` of moves followed by STOP, optimised under the *maximum-
  likelihood observation* assumption of Platt, Tedrake, Kaelbling & Lozano-Pérez
  (2010): the belief mean follows the motion model, and the covariance goes through
  the Kalman update with the observation noise of the predicted mean (each
  observation equals its prediction, so the mean is never corrected). The belief
  dynamics, hence the cost, are deterministic.
* **Belief-feedback policy** (:func:`train_feedback_policy`,
  :func:`feedback_planner`): a small MLP ``a = pi_theta(mean, cov, t)`` trained on
  the sampled expected cost of closed-loop rollouts (true state, noisy
  observations, EKF update; every draw reparameterised from fixed keys), back-
  propagated through the ``lax.scan`` over time.

Moves are parameterised as ``u = max_move * tanh(theta)``, so every plan lies in
the model's action box. The cost of a horizon-``T`` plan from ``N(m_0, P_0)`` is::

    control_weight * sum_t step_cost * |u_t|^2
      + goal_weight * |m_T - goal|^2 + cov_weight * trace(P_T[:2, :2])

(the closed-loop cost uses the true final position in place of ``m_T``).
"""
from __future__ import annotations

import dataclasses
import functools
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax

from pomdpjax.beliefs.gaussian import Gaussian, kalman_update
from pomdpjax.envs.lightdark import LightDark
from pomdpjax.policies import Planner, belief_update

__all__ = ["GradientPlanConfig", "check_model", "moves_from_params", "ml_belief_rollout",
           "plan_cost", "optimize_plan", "open_loop_planner", "init_policy_params",
           "policy_moves", "closed_loop_cost", "train_feedback_policy", "feedback_planner"]


@dataclasses.dataclass(frozen=True)
class GradientPlanConfig:
    """Settings of both planners (static).

    Attributes:
      horizon: moves ``T`` before STOP (int > 0).
      control_weight, goal_weight, cov_weight: weights of the control cost, the
        squared final distance to the goal and the final position variance
        (``trace(P_T[:2, :2])``), each >= 0.
      learning_rate: Adam's step size for plans (> 0).
      policy_learning_rate: Adam's step size for the policy's training (> 0).
      num_steps: Adam steps of a plan from scratch (open loop) or of the policy's
        training (int > 0).
      replan_steps: Adam steps of each receding-horizon replan, warm-started from
        the previous plan; 0 executes the first plan unchanged (int >= 0).
      batch_size: closed-loop rollouts per training step of the policy (int > 0).
      hidden: width of the policy's hidden layers (int > 0).
    """

    horizon: int = 12
    control_weight: float = 1.0
    goal_weight: float = 10.0
    cov_weight: float = 50.0
    learning_rate: float = 0.1
    policy_learning_rate: float = 0.01
    num_steps: int = 300
    replan_steps: int = 10
    batch_size: int = 64
    hidden: int = 32

    def __post_init__(self):
        for name in ("horizon", "num_steps", "batch_size", "hidden"):
            v = getattr(self, name)
            if not (isinstance(v, (int, np.integer)) and not isinstance(v, bool) and v > 0):
                raise ValueError(f"{name} must be an int > 0, got {v!r}")
        if not (isinstance(self.replan_steps, (int, np.integer)) and self.replan_steps >= 0):
            raise ValueError(f"replan_steps must be an int >= 0, got {self.replan_steps!r}")
        for name in ("control_weight", "goal_weight", "cov_weight"):
            if not float(getattr(self, name)) >= 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)!r}")
        for name in ("learning_rate", "policy_learning_rate"):
            if not float(getattr(self, name)) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)!r}")


def check_model(model: Any, name: str = "model") -> None:
    """Raise ``TypeError`` unless ``model`` is a continuous-move LightDark."""
    if not isinstance(model, LightDark):
        raise TypeError(f"{name} must be a LightDark (make_lightdark(continuous=True)), got "
                        f"{type(model).__name__}")
    if not model.continuous:
        raise TypeError(f"{name} must have continuous moves: build it with "
                        f"make_lightdark(continuous=True)")


def _check_moves(moves: Any, horizon: int, name: str) -> jax.Array:
    u = jnp.asarray(moves, jnp.float32)
    if u.shape != (horizon, 2):
        raise ValueError(f"{name} must have shape [horizon={horizon}, 2] (dx, dy), got "
                         f"{u.shape}")
    return u


def _belief_parts(belief: Any, name: str = "belief") -> tuple[jax.Array, jax.Array]:
    """(mean float32[3], cov float32[3, 3]) of a LightDark Gaussian belief."""
    if not isinstance(belief, Gaussian):
        raise TypeError(f"{name} must be a Gaussian belief over (x, y, stopped), got "
                        f"{type(belief).__name__}")
    if belief.mean.shape != (3,) or belief.cov.shape != (3, 3):
        raise ValueError(f"{name} must have mean [3] and cov [3, 3], got {belief.mean.shape} "
                         f"and {belief.cov.shape}")
    return belief.mean, belief.cov


def moves_from_params(theta: jax.Array, max_move: float) -> jax.Array:
    """float32[T, 2] moves ``max_move * tanh(theta)`` (inside the action box)."""
    return max_move * jnp.tanh(theta)


def _params_from_moves(moves: jax.Array, max_move: float) -> jax.Array:
    """The ``theta`` of :func:`moves_from_params` for ``moves`` (clipped just inside
    the box, where ``arctanh`` is finite)."""
    return jnp.arctanh(jnp.clip(moves / max_move, -0.999, 0.999))


def _action(move: jax.Array) -> jax.Array:
    """float32[3] continuous LightDark move ``(dx, dy, stop=0)``."""
    return jnp.concatenate([move, jnp.zeros((1,), move.dtype)])


def ml_belief_rollout(model: LightDark, mean: jax.Array, cov: jax.Array, moves: jax.Array,
                      active: jax.Array | None = None) -> tuple[jax.Array, jax.Array]:
    """Belief dynamics under maximum-likelihood observations.

    Args:
      model: continuous LightDark; mean: float32[3]; cov: float32[3, 3];
      moves: float32[T, 2]; active: optional bool[T], steps to apply (the belief is
        held on inactive ones; default all).
    Returns:
      (means float32[T + 1, 3], covs float32[T + 1, 3, 3]), the initial belief first.
    """
    if active is None:
        active = jnp.ones(moves.shape[:1], bool)

    def step(carry, x):
        m, P = carry
        u, on = x
        a = _action(u)
        o = model.obs_mean(model.transition_mean(m, a), a)      # the predicted observation
        m2, P2, _ = kalman_update(m, P, model, a, o)
        m2, P2 = jnp.where(on, m2, m), jnp.where(on, P2, P)
        return (m2, P2), (m2, P2)

    _, (ms, Ps) = jax.lax.scan(step, (mean, cov), (moves, active))
    return jnp.concatenate([mean[None], ms]), jnp.concatenate([cov[None], Ps])


def _terminal_cost(model: LightDark, cfg: GradientPlanConfig, xy: jax.Array,
                   cov: jax.Array) -> jax.Array:
    return (cfg.goal_weight * jnp.sum((xy - model.goal) ** 2)
            + cfg.cov_weight * jnp.trace(cov[:2, :2]))


def plan_cost(model: LightDark, mean: jax.Array, cov: jax.Array, moves: jax.Array,
              cfg: GradientPlanConfig, active: jax.Array | None = None) -> jax.Array:
    """float32 cost of ``moves`` (float32[T, 2]) from ``N(mean, cov)`` under
    maximum-likelihood observations (see the module docstring)."""
    if active is None:
        active = jnp.ones(moves.shape[:1], bool)
    ms, Ps = ml_belief_rollout(model, mean, cov, moves, active)
    control = model.step_cost * jnp.sum(jnp.where(active[:, None], moves ** 2, 0.0))
    return cfg.control_weight * control + _terminal_cost(model, cfg, ms[-1, :2], Ps[-1])


def _adam(cfg: GradientPlanConfig, policy: bool = False):
    return optax.adam(cfg.policy_learning_rate if policy else cfg.learning_rate)


def _adam_steps(loss, params, opt, opt_state, num_steps: int):
    """``num_steps`` Adam steps on ``loss(params, i)`` (``i``: the step, int32) in
    one ``lax.scan``. Returns (params, opt_state, losses float32[num_steps]), each
    loss taken before its step."""
    def step(carry, i):
        p, s = carry
        value, g = jax.value_and_grad(loss)(p, i)
        upd, s = opt.update(g, s, p)
        return (optax.apply_updates(p, upd), s), value

    (params, opt_state), losses = jax.lax.scan(step, (params, opt_state), jnp.arange(num_steps))
    return params, opt_state, losses


def _straight_params(model: LightDark, mean: jax.Array, horizon: int) -> jax.Array:
    """theta of the straight line from the mean to the goal in ``horizon`` equal moves."""
    step = (model.goal - mean[:2]) / horizon
    frac = jnp.clip(step / model.max_move, -0.95, 0.95)
    return jnp.broadcast_to(jnp.arctanh(frac), (horizon, 2)).astype(jnp.float32)


def optimize_plan(model: LightDark, belief: Gaussian,
                  cfg: GradientPlanConfig = GradientPlanConfig(), init_moves: Any | None = None,
                  num_steps: int | None = None) -> tuple[jax.Array, jax.Array]:
    """Optimise a horizon-``cfg.horizon`` open-loop plan from ``belief`` with Adam.

    Args:
      model: continuous LightDark (``make_lightdark(continuous=True)``).
      belief: its Gaussian belief (mean [3], cov [3, 3]).
      cfg: settings (:class:`GradientPlanConfig`).
      init_moves: float[T, 2] initial moves strictly inside the box; default the
        straight line from the mean to the goal.
      num_steps: Adam steps (default ``cfg.num_steps``).
    Returns:
      (moves float32[T, 2], costs float32[num_steps + 1]): the optimised moves and
      the cost before each step and after the last. Deterministic (no draws).
    Raises:
      TypeError: naming ``model`` or ``belief``; ValueError: naming ``init_moves``
        or ``num_steps``.
    """
    check_model(model)
    mean, cov = _belief_parts(belief)
    n = cfg.num_steps if num_steps is None else num_steps
    if not (isinstance(n, (int, np.integer)) and not isinstance(n, bool) and n > 0):
        raise ValueError(f"num_steps must be an int > 0, got {num_steps!r}")
    if init_moves is None:
        theta0 = _straight_params(model, mean, cfg.horizon)
    else:
        u0 = _check_moves(init_moves, cfg.horizon, "init_moves")
        theta0 = _params_from_moves(u0, model.max_move)
    return _optimize(model, mean, cov, theta0, cfg, n)


@functools.partial(jax.jit, static_argnums=(4, 5))
def _optimize(model, mean, cov, theta0, cfg, num_steps):
    loss = lambda th, i=0: plan_cost(model, mean, cov, moves_from_params(th, model.max_move), cfg)
    opt = _adam(cfg)
    theta, _, losses = _adam_steps(loss, theta0, opt, opt.init(theta0), num_steps)
    final = loss(theta)
    return moves_from_params(theta, model.max_move), jnp.concatenate([losses, final[None]])


# ----- the open-loop planner (receding horizon) -------------------------------------
_STOP = np.array([0.0, 0.0, 1.0], np.float32)      # numpy: importing starts no backend


def _shift(tree: Any, horizon: int) -> Any:
    """Advance every ``[horizon, ...]`` leaf by one step (the last row becomes 0)."""
    def roll(x):
        if x.ndim == 0 or x.shape[0] != horizon:
            return x
        return jnp.concatenate([x[1:], jnp.zeros_like(x[:1])])
    return jax.tree_util.tree_map(roll, tree)


def _move_cost(model: LightDark, action: jax.Array) -> jax.Array:
    """float32 ``step_cost * (dx² + dy²)`` of a move, 0 for STOP (what the
    environment charges, before any terminal reward)."""
    return jnp.where(action[2] >= 0.5, 0.0, model.step_cost * jnp.sum(action[:2] ** 2))


def open_loop_planner(cfg: GradientPlanConfig = GradientPlanConfig(),
                      initial_moves: Any | None = None,
                      name: str = "gradient-open-loop") -> Planner:
    """The open-loop plan behind the :class:`~pomdpjax.policies.Planner` interface.

    ``init`` optimises a plan from the initial belief (``cfg.num_steps`` Adam steps
    from the straight line to the goal), or takes ``initial_moves`` (float[T, 2]).
    Step ``t < T`` plays the first remaining move after ``cfg.replan_steps`` Adam
    steps on the remaining ``T - t`` moves from the current belief (shrinking
    receding horizon, warm-started from the previous plan and Adam state); with
    ``replan_steps=0`` the first plan runs unchanged. Step ``t >= T`` plays STOP.
    Planner state: ``(theta float32[T, 2], adam state, t int32)``; info:
    ``plan_cost`` (the replanned cost of the remaining plan) and ``move_cost``
    (the step's control cost, 0 for STOP).
    """
    T = cfg.horizon
    if initial_moves is not None:
        initial_moves = _check_moves(initial_moves, T, "initial_moves")

    def init(key, model, belief):
        del key
        check_model(model)
        if initial_moves is None:
            moves, _ = optimize_plan(model, belief, cfg)
        else:
            moves = initial_moves
        theta = _params_from_moves(moves, model.max_move)
        return theta, _adam(cfg).init(theta), jnp.zeros((), jnp.int32)

    def plan(key, model, belief, state):
        del key
        theta, opt_state, t = state
        mean, cov = _belief_parts(belief)
        active = jnp.arange(T) < T - t
        loss = lambda th, i=0: plan_cost(model, mean, cov, moves_from_params(th, model.max_move),
                                         cfg, active)
        if cfg.replan_steps:
            theta, opt_state, _ = _adam_steps(loss, theta, _adam(cfg), opt_state, cfg.replan_steps)
        move = moves_from_params(theta[0], model.max_move)
        action = jnp.where(t < T, _action(move), _STOP)
        new = (_shift(theta, T), _shift(opt_state, T), t + 1)
        return action, new, {"plan_cost": loss(theta), "move_cost": _move_cost(model, action)}

    return Planner(init, plan, belief_update, name)


# ----- the belief-feedback policy ------------------------------------------------------
def init_policy_params(key: jax.Array, hidden: int = 32) -> dict:
    """MLP parameters (6 features -> ``hidden`` -> ``hidden`` -> 2), float32; the
    last layer starts at zero, so the initial policy stays put."""
    k1, k2 = jax.random.split(key)
    glorot = lambda k, n, m: jax.random.normal(k, (n, m), jnp.float32) * jnp.sqrt(2.0 / (n + m))
    return {"w1": glorot(k1, 6, hidden), "b1": jnp.zeros((hidden,), jnp.float32),
            "w2": glorot(k2, hidden, hidden), "b2": jnp.zeros((hidden,), jnp.float32),
            "w3": jnp.zeros((hidden, 2), jnp.float32), "b3": jnp.zeros((2,), jnp.float32)}


def _features(model: LightDark, mean: jax.Array, cov: jax.Array, frac: jax.Array) -> jax.Array:
    """float32[6]: offsets to the goal and the light, log position stds, time used."""
    d = mean[:2] - model.goal
    light = mean[0] - model.light_x
    log_std = 0.5 * jnp.log(jnp.diagonal(cov)[:2] + 1e-6)
    return jnp.concatenate([d / 3.0, (light / 3.0)[None], log_std, frac[None]]).astype(jnp.float32)


def policy_moves(params: dict, model: LightDark, mean: jax.Array, cov: jax.Array,
                 frac: jax.Array) -> jax.Array:
    """float32[2] move ``pi_theta(mean[3], cov[3, 3], frac)``; ``frac = t / T``."""
    h = jnp.tanh(_features(model, mean, cov, frac) @ params["w1"] + params["b1"])
    h = jnp.tanh(h @ params["w2"] + params["b2"])
    return model.max_move * jnp.tanh(h @ params["w3"] + params["b3"])


def _closed_loop_one(params, model, mean, cov, key, cfg: GradientPlanConfig):
    """Cost of one closed-loop rollout, every draw reparameterised from ``key``."""
    T = cfg.horizon
    k0, kt = jax.random.split(key)
    chol = jnp.linalg.cholesky(cov[:2, :2] + 1e-9 * jnp.eye(2))
    s0 = mean.at[:2].add(chol @ jax.random.normal(k0, (2,), jnp.float32))
    eps = jax.random.normal(kt, (T, 4), jnp.float32)

    def step(carry, x):
        s, m, P = carry
        t, e = x
        u = policy_moves(params, model, m, P, t / T)
        a = _action(u)
        s2 = model.transition_mean(s, a).at[:2].add(model.transition_std * e[:2])
        o = s2[:2] + model.obs_std(s2[0]) * e[2:]
        m2, P2, _ = kalman_update(m, P, model, a, o)
        return (s2, m2, P2), model.step_cost * jnp.sum(u ** 2)

    (s, _, P), costs = jax.lax.scan(step, (s0, mean, cov), (jnp.arange(T, dtype=jnp.float32), eps))
    return cfg.control_weight * jnp.sum(costs) + _terminal_cost(model, cfg, s[:2], P)


def closed_loop_cost(params: dict, model: LightDark, belief: Gaussian, key: jax.Array,
                     cfg: GradientPlanConfig = GradientPlanConfig(),
                     num_rollouts: int | None = None) -> jax.Array:
    """float32 sampled expected cost of the policy from ``belief``: the mean over
    ``num_rollouts`` (default ``cfg.batch_size``) closed-loop rollouts of
    control + goal_weight |s_T - goal|^2 + cov_weight trace(P_T[:2, :2]), with
    the true state ``s``, noisy observations and the EKF belief, all
    reparameterised from ``key`` (so the cost is differentiable in ``params``)."""
    mean, cov = _belief_parts(belief)
    n = cfg.batch_size if num_rollouts is None else num_rollouts
    keys = jax.random.split(key, n)
    one = lambda k: _closed_loop_one(params, model, mean, cov, k, cfg)
    return jnp.mean(jax.vmap(one)(keys))


def train_feedback_policy(key: jax.Array, model: LightDark, belief: Gaussian,
                          cfg: GradientPlanConfig = GradientPlanConfig()):
    """Train the policy with Adam for ``cfg.num_steps`` steps, each on a fresh
    batch of ``cfg.batch_size`` rollouts (keys ``fold_in(key, step)``).

    Returns:
      (params, losses float32[num_steps]): the same key gives the same result.
    Raises:
      TypeError: naming ``key``, ``model`` or ``belief``.
    """
    if not (isinstance(key, jax.Array) and jnp.issubdtype(key.dtype, jax.dtypes.prng_key)):
        raise TypeError(f"key must be a jax.random.key, got {type(key).__name__}")
    check_model(model)
    _belief_parts(belief)
    return _train(key, model, belief, cfg)


@functools.partial(jax.jit, static_argnums=(3,))
def _train(key, model, belief, cfg):
    k_init, k_noise = jax.random.split(key)
    opt = _adam(cfg, policy=True)
    params = init_policy_params(k_init, cfg.hidden)
    loss = lambda q, i: closed_loop_cost(q, model, belief, jax.random.fold_in(k_noise, i), cfg)
    params, _, losses = _adam_steps(loss, params, opt, opt.init(params), cfg.num_steps)
    return params, losses


def feedback_planner(params: dict, cfg: GradientPlanConfig = GradientPlanConfig(),
                     name: str = "gradient-feedback") -> Planner:
    """The trained policy behind the :class:`~pomdpjax.policies.Planner` interface:
    step ``t < T`` plays ``pi_theta(belief.mean, belief.cov, t / T)``, step
    ``t >= T`` plays STOP. Planner state: ``t`` (int32); info: ``move_cost`` (the
    step's control cost, 0 for STOP). The belief is updated by its own EKF
    ``update``."""
    T = cfg.horizon

    def init(key, model, belief):
        del key
        check_model(model)
        _belief_parts(belief)
        return jnp.zeros((), jnp.int32)

    def plan(key, model, belief, t):
        del key
        u = policy_moves(params, model, belief.mean, belief.cov, t.astype(jnp.float32) / T)
        action = jnp.where(t < T, _action(u), _STOP)
        return action, t + 1, {"move_cost": _move_cost(model, action)}

    return Planner(init, plan, belief_update, name)
