"""Object-factored beliefs for :class:`~pomdpjax.models.objects.ObjectPOMDP` models.

One belief per object, a known robot state: memory and update cost grow linearly
with the number of objects, not exponentially. ``sample`` draws each object
independently; ``update`` copies the observed robot state and runs one Bayes (or
particle-filter) update per object, ``vmap``-ed over the object axis. For a model
whose objects are independent given the robot (the :class:`ObjectPOMDP` contract)
:class:`ObjectHistograms` is the exact joint posterior, factored.

Both are ordinary beliefs (``sample``, ``update``): planners and the episode runner
take them with no special case.
"""
from __future__ import annotations

from typing import Any

import chex
import jax
import jax.numpy as jnp

from pomdpjax import sampling
from pomdpjax.beliefs.base import Belief
from pomdpjax.beliefs.histogram import normalise_posterior
from pomdpjax.beliefs.weighted import systematic_resample
from pomdpjax.models.objects import ObjectObservation, ObjectState, num_objects_of
from pomdpjax.models.protocol import check_model_action, is_concrete
from pomdpjax.pytree import pytree_dataclass

__all__ = ["ObjectHistograms", "ObjectParticles"]


def _take(tree: Any, idx: jax.Array) -> Any:
    return jax.tree_util.tree_map(lambda x: x[idx], tree)


def _check_objects_model(model: Any, what: str) -> None:
    if not hasattr(model, "object_obs_log_prob") or not hasattr(model, "num_objects"):
        raise TypeError(f"{what}: model must be an ObjectPOMDP (per-object parts), "
                        f"got {type(model).__name__}")


@pytree_dataclass
class ObjectHistograms(Belief):
    """One exact histogram per object over the model's enumerated object states.

    Attributes:
      robot: the robot's state (known; replaced by each observation's robot part).
      probs: float32[n, V], each row sums to one.
      states: the ``V`` enumerated object states (pytree, leading axis ``V``).
      log_evidence: float32[n], each object's ``log p(z_i | b_i, a)`` at the last
        update (``-inf`` where the observation was impossible: that row is then the
        prediction, not NaN).
    """

    robot: Any
    probs: jax.Array
    states: Any
    log_evidence: jax.Array

    @classmethod
    def from_model(cls, model: Any, robot: Any = None) -> "ObjectHistograms":
        """The model's prior: row ``i`` is ``exp(init_object_log_prob(s, i))`` over
        ``enumerate_object_states()``, normalised; ``robot`` defaults to
        ``model.init_robot(key(0))`` (a model whose start is known ignores the key)."""
        _check_objects_model(model, "ObjectHistograms.from_model")
        states = model.enumerate_object_states()
        idx = jnp.arange(model.num_objects, dtype=jnp.int32)
        logp = jax.vmap(lambda i: jax.vmap(lambda s: model.init_object_log_prob(s, i))(states))(idx)
        if robot is None:
            robot = model.init_robot(jax.random.key(0))
        return cls.create(robot, jax.nn.softmax(logp, axis=-1), states)

    @classmethod
    def create(cls, robot: Any, probs: Any, states: Any) -> "ObjectHistograms":
        """Checked constructor: ``probs`` float32[n, V] rows summing to one
        (checked when concrete), ``states`` with leading axis ``V``."""
        p = jnp.asarray(probs, jnp.float32)
        if p.ndim != 2:
            raise ValueError(f"probs must have shape [num_objects, V], got {p.shape}")
        v = num_objects_of(states)
        if v != p.shape[1]:
            raise ValueError(f"states has leading axis {v}, expected V={p.shape[1]} (probs.shape[1])")
        if is_concrete(p):
            sums = jnp.sum(p, axis=1)
            if bool(jnp.any(p < 0)) or not bool(jnp.allclose(sums, 1.0, atol=1e-4)):
                raise ValueError(f"probs rows must be non-negative and sum to 1, got sums {sums}")
        return cls(robot, p, states, jnp.zeros((p.shape[0],), jnp.float32))

    @property
    def num_objects(self) -> int:
        return int(self.probs.shape[0])

    def sample(self, key: jax.Array) -> ObjectState:
        """A joint state: the robot, and one state per object drawn independently."""
        keys = jax.random.split(key, self.num_objects)
        idx = jax.vmap(sampling.categorical)(keys, self.probs)
        return ObjectState(self.robot, _take(self.states, idx))

    def predict(self, model: Any, action: jax.Array) -> jax.Array:
        """log predicted probabilities float32[n, V] (before the observation): a
        scatter for deterministic objects, else a ``V x V`` log-sum-exp."""
        if model.deterministic_objects:
            succ = jax.vmap(lambda s: model.object_transition(jax.random.key(0), s, self.robot,
                                                              action))(self.states)
            j = jax.vmap(model.object_index)(succ)
            pred = jax.vmap(lambda p: jnp.zeros_like(p).at[j].add(p))(self.probs)
            return jnp.log(pred)
        log_t = jax.vmap(lambda s: jax.vmap(lambda s2: model.object_transition_log_prob(
            s2, s, self.robot, action))(self.states))(self.states)         # [V, V']
        return jax.nn.logsumexp(jnp.log(self.probs)[:, :, None] + log_t[None], axis=1)

    def update(self, key: jax.Array, model: Any, action: jax.Array,
               observation: ObjectObservation) -> "ObjectHistograms":
        """Per-object Bayes: ``b_i'(s') ∝ p(z_i | s', r', a) Σ_s T(s' | s, r, a) b_i(s)``,
        with ``r'`` the observed robot state; ``key`` unused."""
        del key
        _check_objects_model(model, "ObjectHistograms.update")
        check_model_action(model, action)
        log_pred = self.predict(model, action)                            # [n, V]
        robot2 = observation.robot
        log_lik = jax.vmap(lambda z: jax.vmap(lambda s: model.object_obs_log_prob(
            z, s, robot2, action))(self.states))(observation.objects)      # [n, V]
        post, log_z = jax.vmap(normalise_posterior)(log_pred + log_lik, log_pred)
        chex.assert_equal_shape([post, self.probs])
        return ObjectHistograms(robot2, post, self.states, log_z)


@pytree_dataclass
class ObjectParticles(Belief):
    """One particle set per object (a bootstrap filter per object), a known robot.

    Attributes:
      robot: the robot's state (replaced by each observation's robot part).
      particles: the objects' particles, a pytree with leading axes ``[n, P]``.
      ess: float32[n], each object's effective sample size before resampling.
      log_evidence: float32[n], each object's ``log p(z_i | b_i, a)`` estimate
        (``-inf`` where no particle explained the observation: that object's set is
        then the moved particles, unweighted, not NaN).
    """

    robot: Any
    particles: Any
    ess: jax.Array
    log_evidence: jax.Array

    @classmethod
    def from_model(cls, key: jax.Array, model: Any, num_particles: int,
                   robot: Any = None) -> "ObjectParticles":
        """``num_particles`` draws of each object's prior ``init_object(key, i)``."""
        _check_objects_model(model, "ObjectParticles.from_model")
        if isinstance(num_particles, bool) or not isinstance(num_particles, int) or num_particles <= 0:
            raise ValueError(f"num_particles must be a positive int, got {num_particles!r}")
        n = model.num_objects
        keys = jax.random.split(key, n * num_particles).reshape(n, num_particles)
        idx = jnp.arange(n, dtype=jnp.int32)
        parts = jax.vmap(lambda ks, i: jax.vmap(lambda k: model.init_object(k, i))(ks))(keys, idx)
        if robot is None:
            robot = model.init_robot(jax.random.key(0))
        return cls(robot, parts, jnp.full((n,), float(num_particles), jnp.float32),
                   jnp.zeros((n,), jnp.float32))

    @property
    def num_objects(self) -> int:
        return int(self.ess.shape[0])

    @property
    def num_particles(self) -> int:
        return int(jax.tree_util.tree_leaves(self.particles)[0].shape[1])

    def sample(self, key: jax.Array) -> ObjectState:
        """The robot, and one uniformly drawn particle per object, independently."""
        idx = jax.random.randint(key, (self.num_objects,), 0, self.num_particles)
        objs = jax.tree_util.tree_map(lambda x: x[jnp.arange(self.num_objects), idx],
                                      self.particles)
        return ObjectState(self.robot, objs)

    def update(self, key: jax.Array, model: Any, action: jax.Array,
               observation: ObjectObservation) -> "ObjectParticles":
        """Move every particle by ``object_transition``, weight it by
        ``object_obs_log_prob(z_i, ·)``, resample each object's set systematically."""
        _check_objects_model(model, "ObjectParticles.update")
        check_model_action(model, action)
        n, p = self.num_objects, self.num_particles
        k_move, k_res = jax.random.split(key)
        keys = jax.random.split(k_move, n * p).reshape(n, p)
        moved = jax.vmap(jax.vmap(model.object_transition, in_axes=(0, 0, None, None)),
                         in_axes=(0, 0, None, None))(keys, self.particles, self.robot, action)
        robot2 = observation.robot
        logw = jax.vmap(lambda z, objs: jax.vmap(lambda s: model.object_obs_log_prob(
            z, s, robot2, action))(objs))(observation.objects, moved)       # [n, P]
        log_z = jax.nn.logsumexp(logw, axis=1) - jnp.log(p)
        ok = jnp.isfinite(log_z)
        norm = jnp.where(ok[:, None], logw - jax.nn.logsumexp(logw, axis=1, keepdims=True),
                         -jnp.log(p))
        ess = 1.0 / jnp.sum(jnp.exp(2.0 * norm), axis=1)
        anc = jax.vmap(systematic_resample)(jax.random.split(k_res, n), norm)   # [n, P]
        parts = jax.tree_util.tree_map(lambda x: jax.vmap(lambda xi, a: xi[a])(x, anc), moved)
        return ObjectParticles(robot2, parts, ess.astype(jnp.float32), log_z.astype(jnp.float32))
