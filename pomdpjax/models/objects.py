"""Object-oriented (object-factored) POMDPs, after Wandzel et al. (ICRA 2019).

The state of an :class:`ObjectPOMDP` is an :class:`ObjectState`: a ``robot`` part
(any pytree) and an ``objects`` part (a pytree whose leaves carry a leading object
axis of size ``num_objects``). A subclass gives the dynamics of *one* object; the
joint transition, observation and likelihood are those per-object parts applied
with ``jax.vmap`` over the object axis, so the model works for any number of
objects and its cost grows linearly with them::

    robot_transition(key, robot, action)             -> robot'
    object_transition(key, obj, robot, action)       -> obj'   (robot: before the step)
    observe_object(key, obj', robot', action)        -> z      (one object's observation)
    object_obs_log_prob(z, obj', robot', action)     -> float32
    init_robot(key) -> robot;  init_object(key, i) -> obj;  init_object_log_prob(obj, i)
    reward(state, action, next_state)                -> float32 (joint: need not factor)

Observations are :class:`ObjectObservation`: the robot's next state (the robot is
fully observed, as in pomdp-py's multi-object search, whose belief update is handed
the true robot state) and one observation per object. Objects are conditionally
independent given the robot: the object-factored beliefs of
:mod:`pomdpjax.beliefs.objects` keep one belief per object, and their update is a
``vmap`` of per-object Bayes updates, exact for such a model.

Tree search branches on :meth:`ObjectPOMDP.obs_key`, an ``int32[W]`` vector that
encodes the robot's part and every object's observation exactly (no hashing), so
two different joint observations never share a branch.
"""
from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from pomdpjax.models.protocol import POMDP, Action, PRNGKey

__all__ = ["ObjectState", "ObjectObservation", "ObjectPOMDP", "num_objects_of", "int_key", "trees_equal"]


class ObjectState(NamedTuple):
    """A factored state.

    Attributes:
      robot: the robot's state (any pytree; no object axis).
      objects: the objects' states, a pytree whose leaves have a leading axis
        ``num_objects``.
    """

    robot: Any
    objects: Any


class ObjectObservation(NamedTuple):
    """A factored observation.

    Attributes:
      robot: the robot's state after the step (fully observed).
      objects: one observation per object, a pytree with a leading axis
        ``num_objects``.
    """

    robot: Any
    objects: Any


def num_objects_of(objects: Any) -> int:
    """The leading (object) axis of an ``objects`` pytree (static)."""
    leaves = jax.tree_util.tree_leaves(objects)
    if not leaves:
        raise ValueError("objects: expected a pytree with at least one array leaf")
    return int(leaves[0].shape[0])


def trees_equal(a: Any, b: Any) -> jax.Array:
    """bool scalar: every leaf of ``a`` equals the matching leaf of ``b``."""
    same = jax.tree_util.tree_map(lambda x, y: jnp.all(x == y), a, b)
    return jnp.all(jnp.stack(jax.tree_util.tree_leaves(same)))


def int_key(tree: Any, what: str) -> jax.Array:
    """The integer and boolean leaves of ``tree``, flattened into one ``int32[W]``
    vector (an exact key). ``TypeError`` naming ``what`` for a float leaf: a model
    with continuous parts defines its own key."""
    parts = []
    for x in jax.tree_util.tree_leaves(tree):
        x = jnp.asarray(x)
        if not (jnp.issubdtype(x.dtype, jnp.integer) or x.dtype == jnp.bool_):
            raise TypeError(f"{what} has a {x.dtype} leaf: an exact observation key needs "
                            "integer leaves (define robot_obs_key / object_obs_key)")
        parts.append(x.astype(jnp.int32).reshape(-1))
    return jnp.concatenate(parts) if parts else jnp.zeros((0,), jnp.int32)


class ObjectPOMDP(POMDP):
    """Base class of object-factored models (see the module docstring).

    A subclass (a :func:`~pomdpjax.pytree.pytree_dataclass`) defines
    ``num_actions``, ``discount``, :attr:`num_objects` and the per-object parts;
    the joint protocol (``init_state``, ``transition``, ``observe``,
    ``obs_log_prob``, ``transition_log_prob``, ``init_log_prob``, ``obs_key``,
    ``step``) is derived here. For histogram beliefs it also defines
    :meth:`enumerate_object_states` (the ``V`` states one object can be in) and,
    where an object's transition is deterministic, :meth:`object_index` (the
    position of a state in that enumeration), which makes the belief's prediction
    step a scatter instead of a ``V x V`` sum.
    """

    # ----- to define -----------------------------------------------------------
    @property
    def num_objects(self) -> int:
        raise NotImplementedError(f"{type(self).__name__} does not define num_objects")

    def init_robot(self, key: PRNGKey) -> Any:
        raise NotImplementedError(f"{type(self).__name__} does not define init_robot")

    def init_object(self, key: PRNGKey, index: jax.Array) -> Any:
        """A draw of object ``index``'s (int32 scalar) initial state."""
        raise NotImplementedError(f"{type(self).__name__} does not define init_object")

    def init_object_log_prob(self, obj: Any, index: jax.Array) -> jax.Array:
        raise NotImplementedError(f"{type(self).__name__} does not define init_object_log_prob")

    def robot_transition(self, key: PRNGKey, robot: Any, action: Action) -> Any:
        raise NotImplementedError(f"{type(self).__name__} does not define robot_transition")

    def object_transition(self, key: PRNGKey, obj: Any, robot: Any, action: Action) -> Any:
        """One object's next state; ``robot`` is the robot's state before the step.
        Default: the object is static."""
        del key, robot, action
        return obj

    def object_transition_log_prob(self, next_obj: Any, obj: Any, robot: Any,
                                   action: Action) -> jax.Array:
        """Default: 0 where ``next_obj`` is the deterministic successor, else -inf
        (the default ``object_transition`` ignores its key)."""
        succ = self.object_transition(jax.random.key(0), obj, robot, action)
        return jnp.where(trees_equal(succ, next_obj), 0.0, -jnp.inf).astype(jnp.float32)

    def observe_object(self, key: PRNGKey, next_obj: Any, next_robot: Any, action: Action) -> Any:
        raise NotImplementedError(f"{type(self).__name__} does not define observe_object")

    def object_obs_log_prob(self, z: Any, next_obj: Any, next_robot: Any,
                            action: Action) -> jax.Array:
        raise NotImplementedError(f"{type(self).__name__} does not define object_obs_log_prob")

    def enumerate_object_states(self) -> Any:
        """The ``V`` states an object can be in, a pytree with leading axis ``V``."""
        raise NotImplementedError(f"{type(self).__name__} cannot enumerate object states")

    def object_index(self, obj: Any) -> jax.Array:
        """int32 position of ``obj`` in :meth:`enumerate_object_states` (optional)."""
        raise NotImplementedError(f"{type(self).__name__} does not define object_index")

    @property
    def deterministic_objects(self) -> bool:
        """True when ``object_transition`` ignores its key and :meth:`object_index`
        is defined (the histogram prediction is then a scatter)."""
        return False

    def robot_obs_key(self, robot: Any) -> jax.Array:
        """Exact int32[W] key of the robot part; default: its integer leaves."""
        return int_key(robot, f"{type(self).__name__}: the robot state")

    def object_obs_key(self, z: Any) -> jax.Array:
        """Exact int32[W] key of one object's observation; default: its integer leaves."""
        return int_key(z, f"{type(self).__name__}: an object observation")

    # ----- derived -------------------------------------------------------------
    def _object_keys(self, key: PRNGKey) -> jax.Array:
        return jax.random.split(key, self.num_objects)

    def init_state(self, key: PRNGKey) -> ObjectState:
        k_r, k_o = jax.random.split(key)
        idx = jnp.arange(self.num_objects, dtype=jnp.int32)
        objects = jax.vmap(self.init_object)(self._object_keys(k_o), idx)
        return ObjectState(self.init_robot(k_r), objects)

    def init_log_prob(self, state: ObjectState) -> jax.Array:
        """Sum of the objects' prior log-probabilities (the robot's start is known)."""
        idx = jnp.arange(self.num_objects, dtype=jnp.int32)
        return jnp.sum(jax.vmap(self.init_object_log_prob)(state.objects, idx))

    def transition(self, key: PRNGKey, state: ObjectState, action: Action) -> ObjectState:
        k_r, k_o = jax.random.split(key)
        objects = jax.vmap(self.object_transition, in_axes=(0, 0, None, None))(
            self._object_keys(k_o), state.objects, state.robot, action)
        return ObjectState(self.robot_transition(k_r, state.robot, action), objects)

    def observe(self, key: PRNGKey, next_state: ObjectState, action: Action) -> ObjectObservation:
        z = jax.vmap(self.observe_object, in_axes=(0, 0, None, None))(
            self._object_keys(key), next_state.objects, next_state.robot, action)
        return ObjectObservation(next_state.robot, z)

    def object_obs_log_probs(self, observation: ObjectObservation, next_state: ObjectState,
                             action: Action) -> jax.Array:
        """float32[num_objects]: each object's observation log-likelihood."""
        return jax.vmap(self.object_obs_log_prob, in_axes=(0, 0, None, None))(
            observation.objects, next_state.objects, next_state.robot, action)

    def obs_log_prob(self, observation: ObjectObservation, next_state: ObjectState,
                     action: Action) -> jax.Array:
        """Sum over objects, and -inf where the observed robot differs from the state's."""
        robot_ok = trees_equal(observation.robot, next_state.robot)
        total = jnp.sum(self.object_obs_log_probs(observation, next_state, action))
        return jnp.where(robot_ok, total, -jnp.inf).astype(jnp.float32)

    def transition_log_prob(self, next_state: ObjectState, state: ObjectState,
                            action: Action) -> jax.Array:
        """Objects' transition log-probabilities summed; -inf where the robot's next
        state is not the deterministic successor (``robot_transition`` with key 0)."""
        robot2 = self.robot_transition(jax.random.key(0), state.robot, action)
        robot_ok = trees_equal(robot2, next_state.robot)
        lp = jax.vmap(self.object_transition_log_prob, in_axes=(0, 0, None, None))(
            next_state.objects, state.objects, state.robot, action)
        return jnp.where(robot_ok, jnp.sum(lp), -jnp.inf).astype(jnp.float32)

    def obs_key(self, observation: ObjectObservation) -> jax.Array:
        """int32[W]: the robot's key, then each object's, concatenated (exact)."""
        zk = jax.vmap(self.object_obs_key)(observation.objects)
        return jnp.concatenate([self.robot_obs_key(observation.robot), zk.reshape(-1)])
