"""Gaussian beliefs: Kalman filter, extended through ``jax.jacfwd``.

A model usable with :class:`Gaussian` has vector states ``float32[d]`` and exposes
its noise structure::

    transition_mean(state, action) -> float32[d]     # f(s, a)
    transition_cov(state, action)  -> float32[d, d]  # Q(s, a)
    obs_mean(state, action)        -> float32[m]     # h(s', a)
    obs_cov(state, action)         -> float32[m, m]  # R(s', a)

For linear ``f`` and ``h`` the update is the exact Kalman filter; otherwise it is
the extended Kalman filter with Jacobians from ``jax.jacfwd`` at the mean. State-
dependent covariances are evaluated at the (predicted) mean.
"""
from __future__ import annotations

from typing import Any

import chex
import jax
import jax.numpy as jnp
import numpy as np

from pomdpjax.beliefs.base import Belief
from pomdpjax.models.protocol import check_model_action, check_observation, is_concrete
from pomdpjax.pytree import pytree_dataclass

__all__ = ["Gaussian", "kalman_update"]


def kalman_update(mean, cov, model, action, observation):
    """One (extended) Kalman predict + correct step.

    Args:
      mean: float32[d]; cov: float32[d, d]; observation: float32[m].
    Returns:
      (mean', cov', log_evidence) with ``log_evidence = log N(o; h(mu_pred), S)``.
    """
    f = lambda x: model.transition_mean(x, action)
    h = lambda x: model.obs_mean(x, action)
    mu_p = f(mean)
    F = jax.jacfwd(f)(mean)
    P_p = F @ cov @ F.T + model.transition_cov(mean, action)
    y = jnp.asarray(observation, jnp.float32) - h(mu_p)
    H = jax.jacfwd(h)(mu_p)
    Rn = model.obs_cov(mu_p, action)
    S = H @ P_p @ H.T + Rn
    S = 0.5 * (S + S.T)
    chol = jnp.linalg.cholesky(S)
    K = jax.scipy.linalg.cho_solve((chol, True), H @ P_p).T   # P_p H^T S^-1
    mu = mu_p + K @ y
    I_KH = jnp.eye(mean.shape[0], dtype=mean.dtype) - K @ H
    P = I_KH @ P_p @ I_KH.T + K @ Rn @ K.T                    # Joseph form
    P = 0.5 * (P + P.T)
    z = jax.scipy.linalg.solve_triangular(chol, y, lower=True)
    log_ev = -0.5 * (z @ z) - jnp.sum(jnp.log(jnp.diag(chol))) - 0.5 * y.shape[0] * jnp.log(2 * jnp.pi)
    return mu, P, log_ev


@pytree_dataclass
class Gaussian(Belief):
    """A multivariate normal belief ``N(mean, cov)`` over vector states.

    Attributes:
      mean: float32[d].
      cov: float32[d, d], symmetric positive semi-definite.
      log_evidence: float32 scalar of the last update.

    Build one with :meth:`create` (checked, traceable), or with the raw
    constructor ``Gaussian(mean, cov, log_evidence)``, which checks nothing and is
    what ``update`` returns (and what ``jit`` / ``vmap`` rebuild)::

        b = Gaussian.create(jnp.zeros(2), jnp.eye(2))
        b = Gaussian(jnp.zeros(2), jnp.eye(2), jnp.zeros(()))   # the same, unchecked

    A batch of beliefs (leading axes on every field) is a valid pytree for
    ``vmap``; ``sample`` and ``update`` act on one belief.
    """

    mean: jax.Array
    cov: jax.Array
    log_evidence: jax.Array

    @classmethod
    def create(cls, mean: Any, cov: Any, *, atol: float = 1e-6) -> "Gaussian":
        """A checked belief ``N(mean, cov)``, usable under ``jit``, ``vmap`` and ``grad``.

        Args:
          mean: float[..., d]; leading axes make a batch of beliefs.
          cov: float[d, d] (shared by the batch: broadcast to it) or float[..., d, d]
            with the mean's leading axes.
          atol: tolerance of the symmetry and positive semi-definiteness checks.

        Shapes are always checked; symmetry and positive semi-definiteness only
        when ``cov`` is concrete (a traced covariance is used as given).

        Raises:
          ValueError: naming the argument and the expected shape or property.
        """
        m = jnp.asarray(mean, jnp.float32)
        c = jnp.asarray(cov, jnp.float32)
        if m.ndim < 1:
            raise ValueError(f"mean must have shape [d] (or [..., d] for a batch), got {m.shape}")
        d, batch = m.shape[-1], m.shape[:-1]
        if c.ndim < 2 or c.shape[-2:] != (d, d) or c.shape[:-2] not in ((), batch):
            lead = f" or [{', '.join(map(str, batch))}, d={d}, d={d}]" if batch else ""
            raise ValueError(f"cov must have shape [d={d}, d={d}]{lead} to match mean of shape "
                             f"{m.shape}, got {c.shape}")
        if is_concrete(c):
            cn = np.asarray(c, np.float64)
            if not np.allclose(cn, np.swapaxes(cn, -1, -2), atol=atol):
                raise ValueError("cov must be symmetric")
            if np.linalg.eigvalsh(cn).min() < -atol:
                raise ValueError("cov must be positive semi-definite")
        if is_concrete(m) and not np.all(np.isfinite(np.asarray(m))):
            raise ValueError("mean must be finite")
        c = jnp.broadcast_to(c, batch + (d, d))
        return cls(m, c, jnp.zeros(batch, jnp.float32))

    def sample(self, key: jax.Array) -> jax.Array:
        d = self.mean.shape[0]
        chol = jnp.linalg.cholesky(self.cov + 1e-9 * jnp.eye(d, dtype=self.cov.dtype))
        return self.mean + chol @ jax.random.normal(key, (d,), self.mean.dtype)

    def update(self, key: jax.Array, model: Any, action: jax.Array, observation: Any) -> "Gaussian":
        """(Extended) Kalman update (:func:`kalman_update`); ``key`` unused. Concrete
        actions and observations are range-checked against the model's specs."""
        del key
        check_model_action(model, action)
        check_observation(observation, model)
        mu, P, log_ev = kalman_update(self.mean, self.cov, model, action, observation)
        chex.assert_equal_shape([mu, self.mean])
        return Gaussian(mu, P, log_ev.astype(jnp.float32))
