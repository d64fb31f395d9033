"""Linear-Gaussian POMDPs: the model family where the Kalman filter is exact."""
from __future__ import annotations

import jax
import jax.numpy as jnp

from pomdpjax.models.protocol import POMDP, ContinuousActionsError, check_action, check_shapes
from pomdpjax.models.specs import Box, Discrete
from pomdpjax.pytree import pytree_dataclass, static_field

__all__ = ["LinearGaussianPOMDP", "mvn_log_prob"]


def mvn_log_prob(x: jax.Array, mean: jax.Array, cov: jax.Array) -> jax.Array:
    """log N(x; mean, cov) for float32[d] vectors."""
    chol = jnp.linalg.cholesky(cov)
    z = jax.scipy.linalg.solve_triangular(chol, x - mean, lower=True)
    return -0.5 * (z @ z) - jnp.sum(jnp.log(jnp.diag(chol))) - 0.5 * x.shape[0] * jnp.log(2 * jnp.pi)


@pytree_dataclass
class LinearGaussianPOMDP(POMDP):
    """``s' = A s + B[a] + w`` (discrete) or ``s' = A s + B @ a + w`` (continuous),
    ``o = C s' + v``, ``w ~ N(0, Q)``, ``v ~ N(0, Rn)``.

    Attributes:
      A: float32[d, d].
      B: discrete actions (``action_box`` None): float32[num_actions, d], the
        displacement of each action; continuous actions: float32[d, k], the
        control matrix of an action ``a`` float32[k].
      C: float32[m, d]; Q: float32[d, d]; Rn: float32[m, m];
      init_mean: float32[d]; init_cov: float32[d, d];
      goal: float32[d], reward is ``-||s' - goal||²``.
      discount: static float in (0, 1], default 0.95.
      action_box: static optional :class:`~pomdpjax.models.specs.Box` of shape
        ``(k,)``: when given, actions are continuous (``action_spec`` is the box
        and the model has no ``num_actions``).

    Construction checks the discount and the shapes of concrete leaves. A
    continuous action outside the box is an error in eager calls (``step``,
    belief updates); inside ``jit`` it is used as given.

    Example (a 1-D integrator driven by a bounded force)::

        import jax.numpy as jnp
        from pomdpjax.models import Box, LinearGaussianPOMDP
        one = jnp.eye(1)
        m = LinearGaussianPOMDP(A=one, B=one, C=one, Q=0.01 * one, Rn=0.1 * one,
                                init_mean=jnp.zeros(1), init_cov=one, goal=jnp.ones(1),
                                action_box=Box((1,), jnp.float32, -1.0, 1.0))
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
    action_box: Box | None = static_field(default=None)

    def check_arrays(self) -> None:
        box = self.action_box
        if box is not None and (not isinstance(box, Box) or len(box.shape) != 1):
            raise ValueError(f"LinearGaussianPOMDP: action_box must be a Box of shape (k,), got {box!r}")
        b_dims = ("d", "k") if box is not None else ("num_actions", "d")
        known = {"k": box.shape[0]} if box is not None else None
        check_shapes("LinearGaussianPOMDP", {
            "A": (self.A, ("d", "d")), "B": (self.B, b_dims), "C": (self.C, ("m", "d")),
            "Q": (self.Q, ("d", "d")), "Rn": (self.Rn, ("m", "m")),
            "init_mean": (self.init_mean, ("d",)), "init_cov": (self.init_cov, ("d", "d")),
            "goal": (self.goal, ("d",))}, known)

    @property
    def num_actions(self) -> int:
        if self.action_box is not None:
            raise ContinuousActionsError(
                f"LinearGaussianPOMDP with continuous actions ({self.action_box}) has no "
                "num_actions; read action_spec")
        return self.B.shape[0]

    @property
    def action_spec(self) -> Discrete | Box:
        """``Discrete(num_actions)``, or ``action_box`` for continuous actions."""
        if self.action_box is not None:
            return self.action_box
        return Discrete(self.B.shape[0])

    @property
    def observation_spec(self) -> Box:
        """``Box((m,), float32)`` (unbounded)."""
        return Box((self.C.shape[0],), jnp.float32)

    def control(self, a: jax.Array) -> jax.Array:
        """float32[d]: the action's effect, ``B[a]`` or ``B @ a``."""
        if self.action_box is not None:
            return self.B @ jnp.asarray(a, self.B.dtype)
        return self.B[a]

    def transition_mean(self, s, a):
        return self.A @ s + self.control(a)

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
        check_action(a, self.action_spec)
        return jax.random.multivariate_normal(key, self.transition_mean(s, a), self.Q)

    def transition_log_prob(self, s2, s, a):
        return mvn_log_prob(s2, self.transition_mean(s, a), self.Q)

    def observe(self, key, s2, a):
        return jax.random.multivariate_normal(key, self.obs_mean(s2, a), self.Rn)

    def obs_log_prob(self, o, s2, a):
        return mvn_log_prob(o, self.obs_mean(s2, a), self.Rn)

    def reward(self, s, a, s2):
        return -jnp.sum((s2 - self.goal) ** 2)
