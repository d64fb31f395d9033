"""Linear-Gaussian POMDPs: the model family where the Kalman filter is exact."""
from __future__ import annotations

import jax
import jax.numpy as jnp

from pomdpjax.models.base import POMDP
from pomdpjax.pytree import pytree_dataclass, static_field

__all__ = ["LinearGaussianPOMDP", "mvn_log_prob"]


def mvn_log_prob(x: jax.Array, mean: jax.Array, cov: jax.Array) -> jax.Array:
    """log N(x; mean, cov) for float32[d] vectors."""
    chol = jnp.linalg.cholesky(cov)
    z = jax.scipy.linalg.solve_triangular(chol, x - mean, lower=True)
    return -0.5 * (z @ z) - jnp.sum(jnp.log(jnp.diag(chol))) - 0.5 * x.shape[0] * jnp.log(2 * jnp.pi)


@pytree_dataclass
class LinearGaussianPOMDP(POMDP):
    """``s' = A s + B[a] + w``, ``o = C s' + v``, ``w ~ N(0, Q)``, ``v ~ N(0, Rn)``.

    Attributes:
      A: float32[d, d]; B: float32[num_actions, d] (the displacement of each
      discrete action); C: float32[m, d]; Q: float32[d, d]; Rn: float32[m, m];
      init_mean: float32[d]; init_cov: float32[d, d];
      goal: float32[d], reward is ``-||s - goal||²``.
    """

    A: jax.Array
    B: jax.Array
    C: jax.Array
    Q: jax.Array
    Rn: jax.Array
    init_mean: jax.Array
    init_cov: jax.Array
    goal: jax.Array
    discount: float = static_field(default=0.95)

    @property
    def num_actions(self) -> int:
        return self.B.shape[0]

    def transition_mean(self, s, a):
        return self.A @ s + self.B[a]

    def transition_cov(self, s, a):
        return self.Q

    def obs_mean(self, s, a):
        return self.C @ s

    def obs_cov(self, s, a):
        return self.Rn

    def init_state(self, key):
        return jax.random.multivariate_normal(key, self.init_mean, self.init_cov)

    def init_log_prob(self, s):
        return mvn_log_prob(s, self.init_mean, self.init_cov)

    def transition(self, key, s, a):
        return jax.random.multivariate_normal(key, self.transition_mean(s, a), self.Q)

    def transition_log_prob(self, s2, s, a):
        return mvn_log_prob(s2, self.transition_mean(s, a), self.Q)

    def observe(self, key, s2, a):
        return jax.random.multivariate_normal(key, self.obs_mean(s2, a), self.Rn)

    def obs_log_prob(self, o, s2, a):
        return mvn_log_prob(o, self.obs_mean(s2, a), self.Rn)

    def reward(self, s, a, s2):
        return -jnp.sum((s2 - self.goal) ** 2)
