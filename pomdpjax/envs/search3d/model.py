"""3D multi-object search (after Zheng et al., IROS 2021) as an object-factored model.

A robot in an ``n x n x n`` voxel world with static obstacles searches for ``k``
static targets with a frustum camera (:mod:`pomdpjax.envs.search3d.camera`). It
knows the map and its own state, not where the targets are. See ``docs/search3d.md``.

Actions (``int32``, 13)::

    0..5   MOVE along +x, -x, +y, -y, +z, -z (blocked by an obstacle or the edge: no move)
    6..11  LOOK along +x, -x, +y, -y, +z, -z (set the camera direction a - 6, observe)
    12     DETECT (every unfound target in view becomes found)

State: :class:`~pomdpjax.models.objects.ObjectState` with robot
:class:`Search3DRobot` ``(pos int32[3], direction int32)`` and objects
:class:`Search3DObject` ``(voxel int32[k], found bool[k])``.

Observations: the robot's next state and per target :class:`Search3DObjectObs`
``(voxel int32 in [-1, C), found bool)``. After a LOOK, a target whose voxel is in
view is detected at its voxel with probability ``q = alpha / (alpha + beta)``, else
``voxel = -1``; a target out of view, and every target after a move or DETECT,
gives ``-1`` (mos3d's per-voxel planning model: a detection carries the target's
voxel, a miss carries nothing). ``found`` is the target's next found flag.
"""
from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from pomdpjax.envs.search3d import camera
from pomdpjax.envs.search3d.world import Search3DWorld, default_far, random_world
from pomdpjax.models.objects import ObjectPOMDP, ObjectState
from pomdpjax.models.protocol import check_action, check_shapes
from pomdpjax.pytree import device_array, pytree_dataclass, static_field

__all__ = ["Search3DPOMDP", "Search3DRobot", "Search3DObject", "Search3DObjectObs",
           "search3d_model", "make_search3d", "true_state", "environment", "agent",
           "MOVES", "LOOKS", "DETECT", "NUM_ACTIONS", "ACTIONS", "NULL"]

MOVES = tuple(range(6))
LOOKS = tuple(range(6, 12))
DETECT = 12
NUM_ACTIONS = 13
NULL = -1
_AXES = ("+x", "-x", "+y", "-y", "+z", "-z")
ACTIONS = tuple(f"move{a}" for a in _AXES) + tuple(f"look{a}" for a in _AXES) + ("detect",)


@pytree_dataclass
class Search3DRobot:
    """The robot: ``pos`` int32[3] ``(x, y, z)``, ``direction`` int32 (0..5)."""

    pos: jax.Array
    direction: jax.Array


@pytree_dataclass
class Search3DObject:
    """One target: ``voxel`` int32 flat index, ``found`` bool."""

    voxel: jax.Array
    found: jax.Array


@pytree_dataclass
class Search3DObjectObs:
    """One target's observation: ``voxel`` int32 in ``[-1, C)`` (``-1``: not
    detected), ``found`` bool (the target's next found flag)."""

    voxel: jax.Array
    found: jax.Array


@pytree_dataclass
class Search3DPOMDP(ObjectPOMDP):
    """3D multi-object search (see the module docstring); build with
    :func:`search3d_model` or :func:`make_search3d`.

    Leaves: obstacle_mask bool[C], target_voxels int32[k] (the true placements),
    robot_start int32[3], start_direction int32, tan_half_fov, near, far, alpha,
    beta, move_cost (2), look_cost (1), find_reward (1000), view_blocked (``None``
    or bool[C, C]: row ``p``, column ``v``: voxel ``v`` is occluded from a camera at
    voxel ``p``; when given it replaces the obstacle-voxel occlusion march, so that
    a scene's thin occluders, which fill no voxel, can block views). Static: n,
    n_targets, layers (the occlusion march length), discount (0.99), world (the
    :class:`Search3DWorld` or None), prior (``"uniform"``: the agent's, each target
    uniform over the free voxels; ``"world"``: each target at its true voxel).
    """

    obstacle_mask: jax.Array
    target_voxels: jax.Array
    robot_start: jax.Array
    start_direction: jax.Array
    tan_half_fov: jax.Array
    near: jax.Array
    far: jax.Array
    alpha: jax.Array
    beta: jax.Array
    move_cost: jax.Array
    look_cost: jax.Array
    find_reward: jax.Array
    n: int = static_field()
    n_targets: int = static_field()
    layers: int = static_field()
    view_blocked: Any = None
    discount: float = static_field(default=0.99)
    world: Any = static_field(default=None)
    prior: str = static_field(default="uniform")

    num_actions = NUM_ACTIONS

    def check_arrays(self) -> None:
        if self.prior not in ("uniform", "world"):
            raise ValueError(f"Search3DPOMDP: prior must be 'uniform' or 'world', got {self.prior!r}")
        arrays = {"obstacle_mask": (self.obstacle_mask, (self.n ** 3,)),
                  "target_voxels": (self.target_voxels, (self.n_targets,)),
                  "robot_start": (self.robot_start, (3,))}
        if self.view_blocked is not None:
            if getattr(self.view_blocked, "dtype", None) != jnp.bool_:
                raise ValueError(f"{type(self).__name__}: view_blocked must be a bool array, got "
                                 f"dtype {getattr(self.view_blocked, 'dtype', type(self.view_blocked))}")
            arrays["view_blocked"] = (self.view_blocked, (self.n ** 3, self.n ** 3))
        check_shapes(type(self).__name__, arrays)

    @property
    def num_voxels(self) -> int:
        return self.n ** 3

    @property
    def num_objects(self) -> int:
        return self.n_targets

    @property
    def deterministic_objects(self) -> bool:
        return True

    # ----- geometry ------------------------------------------------------------------
    def visible(self, pos: jax.Array, direction: jax.Array, voxel: jax.Array) -> jax.Array:
        """bool: ``voxel`` (int32 flat index) is in view (frustum, not occluded) of the
        camera at ``pos`` int32[3] looking along ``direction``; occluded by the
        obstacle voxels, or by ``view_blocked[voxel(pos), voxel]`` when given."""
        if self.view_blocked is not None:
            v = jnp.asarray(voxel, jnp.int32)
            off = camera.voxel_coords(v, self.n) - jnp.asarray(pos, jnp.int32)
            here = camera.voxel_index(jnp.asarray(pos, jnp.int32), self.n)
            return (camera.in_frustum(off, direction, self.tan_half_fov, self.near, self.far)
                    & ~self.view_blocked[here, v])
        return camera.visible(self.obstacle_mask, self.n, self.layers, self.tan_half_fov,
                              self.near, self.far, pos, direction, voxel)

    def in_view(self, robot: Search3DRobot, voxels: jax.Array) -> jax.Array:
        """bool of ``voxels``' shape (int32 flat indices): in view of ``robot``'s camera."""
        v = jnp.asarray(voxels, jnp.int32)
        flat = jax.vmap(lambda u: self.visible(robot.pos, robot.direction, u))(v.reshape(-1))
        return flat.reshape(v.shape)

    def view_mask(self, robot: Search3DRobot) -> jax.Array:
        """bool[C]: the voxels in view of ``robot``'s camera."""
        return self.in_view(robot, jnp.arange(self.num_voxels, dtype=jnp.int32))

    def move_targets(self, pos: jax.Array) -> tuple[jax.Array, jax.Array]:
        """(int32[6, 3] position after each move, bool[6] the move is possible) from
        ``pos`` int32[3]; an impossible move keeps ``pos``."""
        nxt = jnp.asarray(pos, jnp.int32)[None, :] + jnp.asarray(camera.DIRECTIONS)
        inside = jnp.all((nxt >= 0) & (nxt < self.n), axis=-1)
        free = ~self.obstacle_mask[camera.voxel_index(jnp.clip(nxt, 0, self.n - 1), self.n)]
        ok = inside & free
        return jnp.where(ok[:, None], nxt, pos[None, :]).astype(jnp.int32), ok

    # ----- robot -------------------------------------------------------------------
    def init_robot(self, key: jax.Array | None = None) -> Search3DRobot:
        """The robot's known start (``key`` unused)."""
        del key
        return Search3DRobot(jnp.asarray(self.robot_start, jnp.int32),
                             jnp.asarray(self.start_direction, jnp.int32))

    def robot_transition(self, key: jax.Array, robot: Search3DRobot,
                         action: jax.Array) -> Search3DRobot:
        del key
        check_action(action, self.num_actions)
        a = jnp.asarray(action, jnp.int32)
        pos = jnp.asarray(robot.pos, jnp.int32)
        moved, _ = self.move_targets(pos)
        pos2 = jnp.where(a < 6, moved[jnp.clip(a, 0, 5)], pos)
        look = (a >= 6) & (a < 12)
        d2 = jnp.where(look, a - 6, jnp.asarray(robot.direction, jnp.int32))
        return Search3DRobot(pos2.astype(jnp.int32), d2.astype(jnp.int32))

    # ----- objects -----------------------------------------------------------------
    def _free_logits(self) -> jax.Array:
        return jnp.where(self.obstacle_mask, -jnp.inf, 0.0).astype(jnp.float32)

    def init_object(self, key: jax.Array, index: jax.Array) -> Search3DObject:
        """``prior="uniform"``: uniform over the free voxels; ``"world"``: the
        target's true voxel. Not found."""
        if self.prior == "world":
            v = jnp.asarray(self.target_voxels, jnp.int32)[index]
        else:
            v = jax.random.categorical(key, self._free_logits()).astype(jnp.int32)
        return Search3DObject(v, jnp.asarray(False))

    def init_object_log_prob(self, obj: Search3DObject, index: jax.Array) -> jax.Array:
        v = jnp.asarray(obj.voxel, jnp.int32)
        inside = (v >= 0) & (v < self.num_voxels)
        ok = inside & ~self.obstacle_mask[jnp.clip(v, 0, self.num_voxels - 1)] & ~jnp.asarray(obj.found, bool)
        if self.prior == "world":
            ok = ok & (v == jnp.asarray(self.target_voxels, jnp.int32)[index])
            return jnp.where(ok, 0.0, -jnp.inf).astype(jnp.float32)
        n_free = jnp.sum(~self.obstacle_mask).astype(jnp.float32)
        return jnp.where(ok, -jnp.log(n_free), -jnp.inf).astype(jnp.float32)

    def object_transition(self, key: jax.Array, obj: Search3DObject, robot: Search3DRobot,
                          action: jax.Array) -> Search3DObject:
        """Static voxel; DETECT sets ``found`` when the voxel is in view."""
        del key
        seen = self.visible(robot.pos, robot.direction, obj.voxel)
        detect = jnp.asarray(action, jnp.int32) == DETECT
        return Search3DObject(jnp.asarray(obj.voxel, jnp.int32),
                              jnp.asarray(obj.found, bool) | (detect & seen))

    def enumerate_object_states(self) -> Search3DObject:
        """The ``V = 2 * C`` object states: index ``found * C + voxel``."""
        i = jnp.arange(2 * self.num_voxels, dtype=jnp.int32)
        return Search3DObject(i % self.num_voxels, i >= self.num_voxels)

    def object_index(self, obj: Search3DObject) -> jax.Array:
        return (jnp.asarray(obj.found, jnp.int32) * self.num_voxels + obj.voxel).astype(jnp.int32)

    # ----- observations ------------------------------------------------------------
    def _detectable(self, next_obj: Search3DObject, next_robot: Search3DRobot,
                    action: jax.Array) -> jax.Array:
        a = jnp.asarray(action, jnp.int32)
        look = (a >= 6) & (a < 12)
        return look & self.visible(next_robot.pos, next_robot.direction, next_obj.voxel)

    def observe_object(self, key: jax.Array, next_obj: Search3DObject, next_robot: Search3DRobot,
                       action: jax.Array) -> Search3DObjectObs:
        """Detected at its voxel with probability ``alpha / (alpha + beta)`` when a
        LOOK has it in view, else ``-1``."""
        q = self.alpha / (self.alpha + self.beta)
        hit = self._detectable(next_obj, next_robot, action) & (jax.random.uniform(key) < q)
        z = jnp.where(hit, jnp.asarray(next_obj.voxel, jnp.int32), NULL)
        return Search3DObjectObs(z.astype(jnp.int32), jnp.asarray(next_obj.found, bool))

    def object_obs_log_prob(self, z: Search3DObjectObs, next_obj: Search3DObject,
                            next_robot: Search3DRobot, action: jax.Array) -> jax.Array:
        """log P(z | target, robot', a): ``log q`` for a detection at the target's voxel,
        ``log(1 - q)`` for a miss of a detectable target, 0 for ``-1`` otherwise,
        ``-inf`` for anything else or a ``found`` flag that differs."""
        total = jnp.log(self.alpha + self.beta)
        log_hit, log_miss = jnp.log(self.alpha) - total, jnp.log(self.beta) - total
        can = self._detectable(next_obj, next_robot, action)
        v = jnp.asarray(z.voxel, jnp.int32)
        lp = jnp.where(v == NULL, jnp.where(can, log_miss, 0.0),
                       jnp.where(can & (v == next_obj.voxel), log_hit, -jnp.inf))
        same = jnp.asarray(z.found, bool) == jnp.asarray(next_obj.found, bool)
        return jnp.where(same, lp, -jnp.inf).astype(jnp.float32)

    # ----- exact observation keys ------------------------------------------------------
    def robot_obs_key(self, robot: Search3DRobot) -> jax.Array:
        """int32[1]: ``voxel(pos) * 6 + direction`` (exact)."""
        v = camera.voxel_index(jnp.asarray(robot.pos, jnp.int32), self.n)
        return (v * 6 + jnp.asarray(robot.direction, jnp.int32))[None].astype(jnp.int32)

    def object_obs_key(self, z: Search3DObjectObs) -> jax.Array:
        """int32[1]: ``(voxel + 1) * 2 + found`` (exact)."""
        return ((jnp.asarray(z.voxel, jnp.int32) + 1) * 2 + jnp.asarray(z.found, jnp.int32))[None]

    # ----- reward, termination, legality -------------------------------------------------
    def reward(self, state: ObjectState, action: jax.Array, next_state: ObjectState) -> jax.Array:
        """Move ``-move_cost``, LOOK ``-look_cost``, DETECT ``+find_reward`` per newly
        found target or ``-find_reward`` when none; 0 once every target was found."""
        check_action(action, self.num_actions)
        a = jnp.asarray(action, jnp.int32)
        found, found2 = state.objects.found, next_state.objects.found
        new = jnp.sum(found2 & ~found).astype(jnp.float32)
        r_det = jnp.where(new > 0, new * self.find_reward, -self.find_reward)
        r = jnp.where(a < 6, -self.move_cost, jnp.where(a < 12, -self.look_cost, r_det))
        return jnp.where(jnp.all(found), 0.0, r).astype(jnp.float32)

    def is_terminal(self, state: ObjectState) -> jax.Array:
        """Every target found."""
        return jnp.all(state.objects.found)

    def legal_actions(self, state: ObjectState) -> jax.Array:
        """bool[13]: the moves that change the position, every LOOK, DETECT."""
        _, ok = self.move_targets(jnp.asarray(state.robot.pos, jnp.int32))
        return jnp.concatenate([ok, jnp.ones((7,), bool)])

    def true_state(self) -> ObjectState:
        """The world's actual state: the robot at its start, targets at their voxels."""
        return true_state(self)


def true_state(model: Search3DPOMDP) -> ObjectState:
    """The world's actual initial :class:`ObjectState`."""
    v = jnp.asarray(model.target_voxels, jnp.int32)
    return ObjectState(model.init_robot(), Search3DObject(v, jnp.zeros(v.shape, bool)))


def _require(model: Any, what: str) -> Search3DPOMDP:
    if not isinstance(model, Search3DPOMDP):
        raise TypeError(f"search3d.{what}: expected a Search3DPOMDP, got {type(model).__name__}")
    return model


def environment(model: Search3DPOMDP) -> Search3DPOMDP:
    """The model as the environment: ``init_state`` is the world's true state."""
    return dataclasses.replace(_require(model, "environment"), prior="world")


def agent(model: Search3DPOMDP) -> Search3DPOMDP:
    """The model as the agent knows it: each target uniform over the free voxels."""
    return dataclasses.replace(_require(model, "agent"), prior="uniform")


def _positive(name: str, v: Any) -> float:
    try:
        f = float(v)
    except (TypeError, ValueError):
        raise ValueError(f"search3d: {name} must be a number > 0, got {v!r}") from None
    if not f > 0.0 or not np.isfinite(f):
        raise ValueError(f"search3d: {name} must be a finite number > 0, got {v!r}")
    return f


def search3d_model(world: Search3DWorld, far: float | None = None, *, fov: float = 45.0,
                   near: float = 0.1, alpha: float = 1e5, beta: float = 0.1,
                   move_cost: float = 2.0, look_cost: float = 1.0, find_reward: float = 1000.0,
                   discount: float = 0.99) -> Search3DPOMDP:
    """A :class:`Search3DPOMDP` (the agent's: ``prior="uniform"``) on ``world``.

    Args:
      world: a :class:`Search3DWorld`.  far: the far plane in voxels (> 0); default
        :func:`~pomdpjax.envs.search3d.world.default_far` of ``world.n``.
      fov: full angle in degrees, in (0, 180).  near: >= 0 and < far.
      alpha, beta: > 0; a LOOK detects an in-view target with probability
        ``alpha / (alpha + beta)``.
      move_cost, look_cost, find_reward, discount: see :class:`Search3DPOMDP`.

    Raises:
      ValueError: naming the setting.
    """
    if not isinstance(world, Search3DWorld):
        raise TypeError(f"search3d: world must be a Search3DWorld, got {type(world).__name__}")
    far = _positive("far", default_far(world.n) if far is None else far)
    fov = float(fov)
    if not 0.0 < fov < 180.0:
        raise ValueError(f"search3d: fov must be in (0, 180) degrees, got {fov:g}")
    if not 0.0 <= float(near) < far:
        raise ValueError(f"search3d: near must be >= 0 and < far ({far:g}), got {near!r}")
    alpha, beta = _positive("alpha", alpha), _positive("beta", beta)
    tan_half = float(np.tan(np.radians(fov) / 2.0))
    mask = np.zeros(world.num_voxels, bool)
    mask[[world.index(p) for p in world.obstacles]] = True
    f32 = lambda v: device_array(float(v), np.float32)  # noqa: E731
    return Search3DPOMDP(
        obstacle_mask=device_array(mask, bool),
        target_voxels=device_array([world.index(p) for p in world.targets], np.int32),
        robot_start=device_array(world.robot, np.int32),
        start_direction=device_array(world.direction, np.int32), tan_half_fov=f32(tan_half),
        near=f32(near), far=f32(far), alpha=f32(alpha), beta=f32(beta), move_cost=f32(move_cost),
        look_cost=f32(look_cost), find_reward=f32(find_reward), n=world.n,
        n_targets=world.num_targets, layers=camera.march_layers(world.n, far, tan_half),
        discount=float(discount), world=world)


def make_search3d(n: int, k: int, far: float | None = None, *, seed: int = 0,
                  num_obstacles: int = 0, **settings: Any) -> Search3DPOMDP:
    """:func:`search3d_model` on :func:`~pomdpjax.envs.search3d.world.random_world`
    ``(n, k, num_obstacles, seed)`` (registered as ``search3d-{n}n-{k}k``)."""
    return search3d_model(random_world(n, k, num_obstacles, seed), far, **settings)
