"""PPO's training loop: one jitted ``lax.scan`` of updates (see :mod:`pomdpjax.solvers.ppo`)."""
from __future__ import annotations

import functools
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from pomdpjax.solvers.ppo import nets
from pomdpjax.solvers.ppo.core import Batch, PPOConfig, gae, ppo_loss

__all__ = ["policy_env", "train", "env_sizes"]


def policy_env(env: Any, max_episode_steps: int) -> Any:
    """The environment the policy trains in:
    ``AutoReset(TimeLimit(PrevActionObservation(FlattenObservation(env)), max_episode_steps))``.

    ``env`` is a :class:`pomdpjax.rl.GymEnv` (or a pomdpjax model, wrapped in one).
    """
    from pomdpjax import rl

    if not hasattr(env, "reset"):
        env = rl.GymEnv(env)
    inner = rl.PrevActionObservation(rl.FlattenObservation(env))
    return rl.AutoReset(rl.TimeLimit(inner, max_episode_steps))


def env_sizes(env: Any, env_params: Any) -> tuple[int, int]:
    """``(D, A)``: the length of a policy env's float32 observation and its action count."""
    obs, _ = jax.eval_shape(lambda k: env.reset(k, env_params), jax.random.key(0))
    if obs.ndim != 1 or obs.dtype != jnp.float32:
        raise TypeError(f"env must emit float32[D] observations (wrap it with policy_env), got "
                        f"{obs.dtype}{list(obs.shape)}")
    return int(obs.shape[0]), int(env.action_space(env_params).n)


class _Runner(NamedTuple):
    params: Any
    opt_state: Any
    env_state: Any
    x: jax.Array          # float32[N, D] current observation
    start: jax.Array      # bool[N] the current step begins an episode
    h: jax.Array          # float32[N, H] hidden state before the current step
    ep_ret: jax.Array     # float32[N] undiscounted return so far
    ep_disc: jax.Array    # float32[N] discounted return so far
    ep_len: jax.Array     # int32[N]


def _rollout(env: Any, env_params: Any, cfg: PPOConfig, gamma: float, r: _Runner,
             key: jax.Array) -> tuple[_Runner, tuple[Any, dict[str, jax.Array]]]:
    """``num_steps`` steps of ``num_envs`` environments; returns per-step data [T, N]."""
    def body(r: _Runner, k: jax.Array) -> tuple[_Runner, Any]:
        ka, ke = jax.random.split(k)
        h, logits, value = nets.step(r.params, r.h, r.x, r.start)
        action = jax.random.categorical(ka, logits).astype(jnp.int32)
        logp = jnp.take_along_axis(jax.nn.log_softmax(logits), action[:, None], axis=1)[:, 0]
        keys = jax.random.split(ke, cfg.num_envs)
        obs, state, reward, term, trunc, _ = jax.vmap(
            env.step, in_axes=(0, 0, 0, None))(keys, r.env_state, action, env_params)
        done = jnp.logical_or(term, trunc)
        ep_ret = r.ep_ret + reward
        ep_disc = r.ep_disc + gamma ** r.ep_len.astype(jnp.float32) * reward
        stats = {"done": done, "ret": ep_ret, "disc": ep_disc}
        zero = jnp.zeros_like(ep_ret)
        nxt = r._replace(env_state=state, x=obs, start=done, h=h,
                         ep_ret=jnp.where(done, zero, ep_ret), ep_disc=jnp.where(done, zero, ep_disc),
                         ep_len=jnp.where(done, 0, r.ep_len + 1))
        return nxt, ((r.x, r.start, action, logp, value, reward, done), stats)

    return jax.lax.scan(body, r, jax.random.split(key, cfg.num_steps))


def _epochs(opt: Any, cfg: PPOConfig, params: Any, opt_state: Any, batch: Batch,
            key: jax.Array) -> tuple[Any, Any, dict[str, jax.Array]]:
    """``update_epochs`` shuffled passes over minibatches of environment sequences."""
    mb = cfg.num_envs // cfg.num_minibatches
    grad_fn = jax.value_and_grad(ppo_loss, has_aux=True)

    def minibatch(carry: Any, idx: jax.Array) -> tuple[Any, Any]:
        p, s = carry
        sub = Batch(batch.h0[idx], *(f[:, idx] for f in batch[1:]))
        (loss, aux), g = grad_fn(p, sub, cfg.clip_eps, cfg.vf_coef, cfg.ent_coef)
        upd, s = opt.update(g, s, p)
        return (optax.apply_updates(p, upd), s), {"loss": loss, **aux}

    def epoch(carry: Any, k: jax.Array) -> tuple[Any, Any]:
        perm = jax.random.permutation(k, cfg.num_envs).reshape(cfg.num_minibatches, mb)
        return jax.lax.scan(minibatch, carry, perm)

    (params, opt_state), info = jax.lax.scan(epoch, (params, opt_state),
                                             jax.random.split(key, cfg.update_epochs))
    return params, opt_state, jax.tree_util.tree_map(jnp.mean, info)


def _optimizer(cfg: PPOConfig) -> Any:
    steps = cfg.num_updates * cfg.update_epochs * cfg.num_minibatches
    lr = optax.linear_schedule(cfg.lr, 0.0, steps) if cfg.anneal_lr else cfg.lr
    return optax.chain(optax.clip_by_global_norm(cfg.max_grad_norm), optax.adam(lr, eps=1e-5))


def _update(env: Any, env_params: Any, cfg: PPOConfig, gamma: float, opt: Any, r: _Runner,
            key: jax.Array) -> tuple[_Runner, dict[str, jax.Array]]:
    """One PPO update: rollout, GAE, epochs of minibatch steps; its metrics."""
    k_roll, k_opt = jax.random.split(key)
    h0 = r.h
    r, ((x, start, action, logp, value, reward, done), stats) = _rollout(
        env, env_params, cfg, gamma, r, k_roll)
    _, _, last_value = nets.step(r.params, r.h, r.x, r.start)
    adv, target = gae(reward, value, done, last_value, gamma, cfg.gae_lambda)
    batch = Batch(h0, x, start, action, logp, value, adv, target)
    params, opt_state, info = _epochs(opt, cfg, r.params, r.opt_state, batch, k_opt)
    n = stats["done"].sum()
    denom = jnp.maximum(n, 1).astype(jnp.float32)
    nan = jnp.float32(jnp.nan)
    info["mean_return"] = jnp.where(n > 0, (stats["disc"] * stats["done"]).sum() / denom, nan)
    info["mean_undiscounted_return"] = jnp.where(
        n > 0, (stats["ret"] * stats["done"]).sum() / denom, nan)
    info["episodes"] = n.astype(jnp.int32)
    return r._replace(params=params, opt_state=opt_state), info


@functools.partial(jax.jit, static_argnames=("env", "cfg", "gamma"))
def _train(key: jax.Array, env_params: Any, env: Any, cfg: PPOConfig, gamma: float
           ) -> tuple[Any, dict[str, jax.Array]]:
    e = env.value
    obs_size, num_actions = env_sizes(e, env_params)
    k_init, k_reset, k_train = jax.random.split(key, 3)
    params = nets.init(k_init, obs_size, num_actions, cfg.hidden)
    opt = _optimizer(cfg)
    x, state = jax.vmap(e.reset, in_axes=(0, None))(jax.random.split(k_reset, cfg.num_envs),
                                                     env_params)
    zeros = jnp.zeros((cfg.num_envs,), jnp.float32)
    r = _Runner(params, opt.init(params), state, x, jnp.ones((cfg.num_envs,), bool),
                nets.initial_hidden(params, (cfg.num_envs,)), zeros, zeros,
                jnp.zeros((cfg.num_envs,), jnp.int32))
    r, metrics = jax.lax.scan(functools.partial(_update, e, env_params, cfg, gamma, opt), r,
                              jax.random.split(k_train, cfg.num_updates))
    metrics["env_steps"] = (jnp.arange(1, cfg.num_updates + 1, dtype=jnp.int32)
                            * cfg.num_envs * cfg.num_steps)
    return r.params, metrics


class _Static:
    """Holds an environment as a jit static argument, compared by identity."""

    def __init__(self, value: Any) -> None:
        self.value = value

    def __hash__(self) -> int:
        return id(self.value)

    def __eq__(self, other: object) -> bool:
        return isinstance(other, _Static) and other.value is self.value


_POLICY_ENVS: dict[int, tuple[Any, int, Any]] = {}


def _wrapped(env: Any, max_steps: int) -> Any:
    """``policy_env(env, max_steps)``, built once per (env, max_steps) so that a second
    ``train`` on the same env reuses the compiled loop."""
    hit = _POLICY_ENVS.get(id(env))
    if hit is None or hit[0] is not env or hit[1] != max_steps:
        hit = (env, max_steps, policy_env(env, max_steps))
        _POLICY_ENVS[id(env)] = hit
    return hit[2]


def train(key: jax.Array, env: Any, config: PPOConfig | None = None, wrap: bool = True
          ) -> tuple[nets.Params, dict[str, np.ndarray]]:
    """Train a recurrent PPO policy; returns ``(params, metrics)``.

    Args:
      key: a ``jax.random`` key (same key, env and config: same params).
      env: a :class:`pomdpjax.rl.GymEnv` (or a pomdpjax model), wrapped with
        :func:`policy_env`; with ``wrap=False`` an env that already emits float32[D]
        observations and resets itself (gymnax API, ``default_params``).
      config: :class:`PPOConfig` (default ``PPOConfig()``).

    Returns:
      ``params``: the network (:mod:`pomdpjax.solvers.ppo.nets`); ``metrics``: numpy
      arrays of length ``num_updates``: ``env_steps`` (int32, cumulative),
      ``mean_return`` (discounted return, with ``gamma``, of the episodes that
      finished in the update; NaN if none did), ``mean_undiscounted_return``,
      ``episodes``, ``loss``, ``actor``, ``value``, ``entropy``, ``approx_kl``,
      ``clip_frac``.
    """
    cfg = PPOConfig() if config is None else config
    if not isinstance(cfg, PPOConfig):
        raise TypeError(f"config must be a PPOConfig, got {type(cfg).__name__}")
    if not isinstance(key, jax.Array) or not jnp.issubdtype(key.dtype, jax.dtypes.prng_key):
        raise TypeError(f"key must be a jax.random.key, got {type(key).__name__}")
    e = _wrapped(env, cfg.max_episode_steps) if wrap else env
    env_params = e.default_params
    gamma = float(cfg.gamma if cfg.gamma is not None else _discount(env_params))
    params, metrics = _train(key, env_params, _Static(e), cfg, gamma)
    return params, {k: np.asarray(v) for k, v in metrics.items()}


def _discount(env_params: Any) -> float:
    d = getattr(env_params, "discount", None)
    if d is None:
        raise ValueError("the env's params have no discount: set PPOConfig.gamma")
    return float(d)
