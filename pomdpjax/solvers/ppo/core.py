"""PPO's config, generalized advantage estimation and clipped loss (pure functions)."""
from __future__ import annotations

import dataclasses
import difflib
from typing import Any, Mapping, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from pomdpjax.solvers.ppo import nets

__all__ = ["PPOConfig", "ppo_config", "gae", "ppo_loss", "Batch"]


@dataclasses.dataclass(frozen=True)
class PPOConfig:
    """PPO's settings (all have defaults; see docs/ppo.md for the table).

    ``num_updates = total_steps // (num_envs * num_steps)``; ``num_envs`` must be
    a multiple of ``num_minibatches``. ``gamma=None`` takes the model's discount.
    """

    total_steps: int = 500_000
    num_envs: int = 64
    num_steps: int = 64
    update_epochs: int = 4
    num_minibatches: int = 4
    lr: float = 2.5e-3
    anneal_lr: bool = True
    gamma: float | None = None
    gae_lambda: float = 0.95
    clip_eps: float = 0.2
    ent_coef: float = 0.01
    vf_coef: float = 0.5
    max_grad_norm: float = 0.5
    hidden: int = 64
    max_episode_steps: int = 100

    def __post_init__(self) -> None:
        for f in ("total_steps", "num_envs", "num_steps", "update_epochs", "num_minibatches",
                  "hidden", "max_episode_steps"):
            v = getattr(self, f)
            if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v < 1:
                raise ValueError(f"PPOConfig.{f} must be a positive int, got {v!r}")
        if self.num_envs % self.num_minibatches:
            raise ValueError(f"PPOConfig.num_envs={self.num_envs} must be a multiple of "
                             f"num_minibatches={self.num_minibatches}")
        if self.total_steps < self.num_envs * self.num_steps:
            raise ValueError(f"PPOConfig.total_steps={self.total_steps} is below one update "
                             f"(num_envs * num_steps = {self.num_envs * self.num_steps})")
        for f in ("lr", "clip_eps", "max_grad_norm"):
            if not getattr(self, f) > 0:
                raise ValueError(f"PPOConfig.{f} must be > 0, got {getattr(self, f)!r}")
        for f in ("gae_lambda", "ent_coef", "vf_coef"):
            if not getattr(self, f) >= 0 or (f == "gae_lambda" and self.gae_lambda > 1):
                raise ValueError(f"PPOConfig.{f} must be >= 0{' and <= 1' * (f == 'gae_lambda')}"
                                 f", got {getattr(self, f)!r}")
        if self.gamma is not None and not 0.0 < self.gamma <= 1.0:
            raise ValueError(f"PPOConfig.gamma must be in (0, 1] or None, got {self.gamma!r}")

    @property
    def num_updates(self) -> int:
        return self.total_steps // (self.num_envs * self.num_steps)


def ppo_config(settings: Mapping[str, Any] | None = None, **kw: Any) -> PPOConfig:
    """A :class:`PPOConfig` from a mapping and/or keywords; an unknown key is a
    ``ValueError`` naming it, the valid keys and the closest one."""
    given = {**(settings or {}), **kw}
    names = [f.name for f in dataclasses.fields(PPOConfig)]
    for k in given:
        if k not in names:
            close = difflib.get_close_matches(k, names, n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            raise ValueError(f"unknown PPOConfig key {k!r}{hint}; valid keys: {', '.join(names)}")
    return PPOConfig(**given)


def gae(rewards: jax.Array, values: jax.Array, dones: jax.Array, last_value: jax.Array,
        gamma: float, lam: float) -> tuple[jax.Array, jax.Array]:
    """Generalized advantage estimation, a reverse ``lax.scan`` over time.

    Args:
      rewards, values: float32[T, ...]; ``values[t]`` the critic at step ``t``.
      dones: bool[T, ...], the episode ended with step ``t`` (no bootstrap past it).
      last_value: float32[...], the critic at the step after the last.
      gamma, lam: discount and GAE's lambda.

    Returns:
      ``(advantages, targets)`` float32[T, ...], ``targets = advantages + values``.
    """
    next_values = jnp.concatenate([values[1:], last_value[None]], axis=0)
    notdone = 1.0 - dones.astype(jnp.float32)
    deltas = rewards + gamma * next_values * notdone - values

    def body(acc: jax.Array, inp: tuple[jax.Array, jax.Array]) -> tuple[jax.Array, jax.Array]:
        delta, nd = inp
        acc = delta + gamma * lam * nd * acc
        return acc, acc

    _, adv = jax.lax.scan(body, jnp.zeros_like(last_value), (deltas, notdone), reverse=True)
    return adv, adv + values


class Batch(NamedTuple):
    """Rollout data, time-major: ``T`` steps by ``B`` environments.

    Attributes:
      h0: float32[B, H], the hidden state before step 0 (before its reset);
      x: float32[T, B, D] inputs; start: bool[T, B] the step begins an episode;
      action: int32[T, B]; logp: float32[T, B] the behaviour log-probability;
      value: float32[T, B] the behaviour value; advantage, target: float32[T, B].
    """

    h0: jax.Array
    x: jax.Array
    start: jax.Array
    action: jax.Array
    logp: jax.Array
    value: jax.Array
    advantage: jax.Array
    target: jax.Array


def ppo_loss(params: nets.Params, batch: Batch, clip_eps: float, vf_coef: float,
             ent_coef: float) -> tuple[jax.Array, dict[str, jax.Array]]:
    """PPO's clipped objective on a minibatch of sequences (to minimize).

    The network is unrolled from ``batch.h0`` with resets at ``batch.start``.
    Advantages are normalized over the minibatch. ``loss = actor + vf_coef *
    value - ent_coef * entropy`` with ``actor = -mean(min(ratio A, clip(ratio, 1 -
    eps, 1 + eps) A))`` and ``value = 0.5 mean(max((v - target)^2, (v_clip -
    target)^2))``, ``v_clip = v_old + clip(v - v_old, -eps, eps)``.

    Returns:
      ``(loss float32[], aux)``, aux: actor, value, entropy, approx_kl, clip_frac.
    """
    _, logits, values = nets.unroll(params, batch.h0, batch.x, batch.start)
    logp_all = jax.nn.log_softmax(logits)
    logp = jnp.take_along_axis(logp_all, batch.action[..., None], axis=-1)[..., 0]
    log_ratio = logp - batch.logp
    ratio = jnp.exp(log_ratio)
    adv = batch.advantage
    adv = (adv - adv.mean()) / (adv.std() + 1e-8)
    actor = -jnp.mean(jnp.minimum(ratio * adv, jnp.clip(ratio, 1 - clip_eps, 1 + clip_eps) * adv))
    v_clip = batch.value + jnp.clip(values - batch.value, -clip_eps, clip_eps)
    value = 0.5 * jnp.mean(jnp.maximum((values - batch.target) ** 2,
                                       (v_clip - batch.target) ** 2))
    entropy = -jnp.mean(jnp.sum(jnp.exp(logp_all) * logp_all, axis=-1))
    loss = actor + vf_coef * value - ent_coef * entropy
    aux = {"actor": actor, "value": value, "entropy": entropy,
           "approx_kl": jnp.mean(ratio - 1.0 - log_ratio),
           "clip_frac": jnp.mean((jnp.abs(ratio - 1.0) > clip_eps).astype(jnp.float32))}
    return loss, aux

