"""pomdp-py's 2D multi-object search (MOS) as an object-factored pomdpjax model.

A robot on a grid with obstacles searches for ``n`` static targets. It knows the
map and its own pose, not where the targets are. See ``docs/mos.md``.

Actions (``int32``)::

    0 NORTH (y - 1)  1 SOUTH (y + 1)  2 EAST (x + 1)  3 WEST (x - 1)  4 LOOK  5 FIND

A move sets the robot's direction to the move's (0 east, 1 south, 2 west, 3 north);
a move off the grid or into an obstacle leaves the whole pose unchanged.

State: :class:`~pomdpjax.models.objects.ObjectState` with robot
:class:`MosRobot` ``(pose int32[3], last_look bool, finds int32)`` and objects
:class:`MosObject` ``(cell int32[n], found bool[n])``; a cell is ``y * width + x``.

Find marks as found every target whose cell is on a beam of the sensor (pomdp-py's
``valid_beam``) from the robot's pose; as in pomdp-py, this happens whether or not
the previous action was Look, but a Find not right after a Look costs 1000.

Observations: :class:`~pomdpjax.models.objects.ObjectObservation` with the robot's
next state and per target :class:`MosObjectObs` ``(cell int32 in [-1, cells), found
bool)``; ``cell = -1`` is "not observed". Only Look observes (other actions give
``-1``). After a Look, with ``eps = epsilon``, ``(a, b, c) = (eps, (1-eps)/2,
(1-eps)/2)`` when the target's cell is in the sensor's range region (pomdp-py's
``within_range``), else ``((1-eps)/2, (1-eps)/2, eps)``:

* with probability ``a`` the true cell plus Gaussian noise (``sigma`` per axis),
  rounded to the nearest cell and clipped to the grid, so that
  ``P(z_x) = Phi((z_x + 1/2 - x) / sigma) - Phi((z_x - 1/2 - x) / sigma)`` with the
  outermost cells taking the tails, and likewise for ``y``;
* with probability ``b`` a cell uniform over the grid;
* with probability ``c`` nothing (``-1``).

:meth:`MosPOMDP.object_obs_log_prob` is the log of that distribution over
``{-1} U cells`` (``found`` must equal the target's next ``found``).
"""
from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.scipy.special import ndtr

from pomdpjax.envs.mos.sensors import (DEFAULT_SENSOR, Fan, SensorConfig, build_fan,
                                       cells_in_view, parse_sensor, view_mask)
from pomdpjax.envs.mos.world import World, parse_world, random_world, world_from_name
from pomdpjax.models.objects import ObjectObservation, ObjectPOMDP, ObjectState
from pomdpjax.models.protocol import check_action, check_shapes
from pomdpjax.pytree import device_array, pytree_dataclass, static_field

__all__ = ["MosPOMDP", "MosRobot", "MosObject", "MosObjectObs", "make_mos", "make_random_mos",
           "true_state", "environment", "agent", "NORTH", "SOUTH", "EAST", "WEST", "LOOK", "FIND", "ACTIONS", "NULL"]

NORTH, SOUTH, EAST, WEST, LOOK, FIND = 0, 1, 2, 3, 4, 5
ACTIONS = ("north", "south", "east", "west", "look", "find")
NULL = -1
#: (dx, dy, direction) of NORTH, SOUTH, EAST, WEST; direction d is the angle d * pi / 2.
_MOVES = np.array([[0, -1, 3], [0, 1, 1], [1, 0, 0], [-1, 0, 2]], dtype=np.int32)


@pytree_dataclass
class MosRobot:
    """The robot: ``pose`` int32[3] ``(x, y, direction)``, ``last_look`` bool (the
    last action was LOOK), ``finds`` int32 (FIND actions so far)."""

    pose: jax.Array
    last_look: jax.Array
    finds: jax.Array


@pytree_dataclass
class MosObject:
    """One target: ``cell`` int32 flat index, ``found`` bool."""

    cell: jax.Array
    found: jax.Array


@pytree_dataclass
class MosObjectObs:
    """One target's observation: ``cell`` int32 in ``[-1, cells)`` (``-1`` none),
    ``found`` bool (the target's next ``found``)."""

    cell: jax.Array
    found: jax.Array


@pytree_dataclass
class MosPOMDP(ObjectPOMDP):
    """Multi-object search (see the module docstring); build with :func:`make_mos`.

    Leaves: obstacle_mask bool[C], obstacle_cells int32[n_obs], target_cells
    int32[n] (the world's true placements), robot_start int32[3], fan
    (:class:`~pomdpjax.envs.mos.sensors.Fan`), sigma, epsilon, move_cost (2),
    look_cost (1), find_reward (1000). Static: width, length, n_targets, discount
    (0.99), stop_after_finds (True: terminal after ``n_targets`` FINDs, pomdp-py's
    demo stop), world (the :class:`~pomdpjax.envs.mos.world.World`, or None:
    drawing only; a batch of worlds stacked with ``vmap`` sets it to None),
    prior (``"uniform"``: the agent's prior, every cell; ``"world"``: the
    environment's start, each target at its true cell; see :func:`environment`).
    """

    obstacle_mask: jax.Array
    obstacle_cells: jax.Array
    target_cells: jax.Array
    robot_start: jax.Array
    fan: Fan
    sigma: jax.Array
    epsilon: jax.Array
    move_cost: jax.Array
    look_cost: jax.Array
    find_reward: jax.Array
    width: int = static_field()
    length: int = static_field()
    n_targets: int = static_field()
    discount: float = static_field(default=0.99)
    stop_after_finds: bool = static_field(default=True)
    world: Any = static_field(default=None)
    prior: str = static_field(default="uniform")

    num_actions = 6

    def check_arrays(self) -> None:
        if self.prior not in ("uniform", "world"):
            raise ValueError(f"MosPOMDP: prior must be 'uniform' or 'world', got {self.prior!r}")
        check_shapes(type(self).__name__, {
            "obstacle_mask": (self.obstacle_mask, (self.width * self.length,)),
            "target_cells": (self.target_cells, (self.n_targets,)),
            "robot_start": (self.robot_start, (3,))})

    @property
    def num_cells(self) -> int:
        return self.width * self.length

    @property
    def num_objects(self) -> int:
        return self.n_targets

    @property
    def deterministic_objects(self) -> bool:
        return True

    # ----- robot ------------------------------------------------------------------
    def init_robot(self, key: jax.Array | None = None) -> MosRobot:
        """The robot's known start (``key`` unused)."""
        del key
        return MosRobot(jnp.asarray(self.robot_start, jnp.int32), jnp.asarray(False),
                        jnp.asarray(0, jnp.int32))

    def move_targets(self, pose: jax.Array) -> tuple[jax.Array, jax.Array]:
        """(int32[4, 3] pose after each move, bool[4] the move is possible) from
        ``pose`` int32[3]; an impossible move (off the grid, into an obstacle)
        keeps ``pose``."""
        m = jnp.asarray(_MOVES)
        x, y = pose[0] + m[:, 0], pose[1] + m[:, 1]
        inside = (x >= 0) & (x < self.width) & (y >= 0) & (y < self.length)
        cell = jnp.clip(y * self.width + x, 0, self.num_cells - 1)
        ok = inside & ~self.obstacle_mask[cell]
        moved = jnp.stack([x, y, m[:, 2]], axis=-1)
        return jnp.where(ok[:, None], moved, pose[None, :]).astype(jnp.int32), ok

    def robot_transition(self, key: jax.Array, robot: MosRobot, action: jax.Array) -> MosRobot:
        del key
        check_action(action, self.num_actions)
        a = jnp.asarray(action, jnp.int32)
        pose = jnp.asarray(robot.pose, jnp.int32)
        poses, _ = self.move_targets(pose)
        pose2 = jnp.where(a < LOOK, poses[jnp.clip(a, 0, 3)], pose)
        return MosRobot(pose2, a == LOOK, (robot.finds + (a == FIND)).astype(jnp.int32))

    # ----- objects ----------------------------------------------------------------
    def init_object(self, key: jax.Array, index: jax.Array) -> MosObject:
        """``prior="uniform"``: uniform over every cell (obstacles and the robot's
        cell included, as pomdp-py's uniform prior); ``"world"``: the target's true
        cell. Not found."""
        if self.prior == "world":
            cell = jnp.asarray(self.target_cells, jnp.int32)[index]
        else:
            cell = jax.random.randint(key, (), 0, self.num_cells, jnp.int32)
        return MosObject(cell, jnp.asarray(False))

    def init_object_log_prob(self, obj: MosObject, index: jax.Array) -> jax.Array:
        ok = (obj.cell >= 0) & (obj.cell < self.num_cells) & ~jnp.asarray(obj.found, bool)
        if self.prior == "world":
            hit = obj.cell == jnp.asarray(self.target_cells, jnp.int32)[index]
            return jnp.where(ok & hit, 0.0, -jnp.inf).astype(jnp.float32)
        return jnp.where(ok, -jnp.log(float(self.num_cells)), -jnp.inf).astype(jnp.float32)

    def in_view(self, pose: jax.Array, cells: jax.Array, region: str = "in_range") -> jax.Array:
        """bool of ``cells``' shape: covered by the sensor from ``pose`` (see
        :func:`~pomdpjax.envs.mos.sensors.cells_in_view`)."""
        return cells_in_view(self.fan, pose, cells, self.width, self.obstacle_cells, region)

    def view_mask(self, pose: jax.Array, region: str = "in_range") -> jax.Array:
        """bool[C]: the cells covered from ``pose``."""
        return view_mask(self.fan, pose, self.width, self.length, self.obstacle_cells, region)

    def object_transition(self, key: jax.Array, obj: MosObject, robot: MosRobot,
                          action: jax.Array) -> MosObject:
        """Static cell; FIND sets ``found`` when the cell is on a beam."""
        del key
        seen = self.in_view(robot.pose, obj.cell, "on_beam")
        find = jnp.asarray(action, jnp.int32) == FIND
        return MosObject(jnp.asarray(obj.cell, jnp.int32), jnp.asarray(obj.found, bool) | (find & seen))

    def enumerate_object_states(self) -> MosObject:
        """The ``V = 2 * C`` object states: index ``found * C + cell``."""
        i = jnp.arange(2 * self.num_cells, dtype=jnp.int32)
        return MosObject(i % self.num_cells, i >= self.num_cells)

    def object_index(self, obj: MosObject) -> jax.Array:
        return (jnp.asarray(obj.found, jnp.int32) * self.num_cells + obj.cell).astype(jnp.int32)

    # ----- observations -------------------------------------------------------------
    def event_probs(self, next_obj: MosObject, next_robot: MosRobot) -> tuple[jax.Array, ...]:
        """float32 ``(a, b, c)``: true cell + noise, uniform cell, nothing (after LOOK)."""
        inside = self.in_view(next_robot.pose, next_obj.cell, "in_range")
        eps = jnp.asarray(self.epsilon, jnp.float32)
        rest = (1.0 - eps) / 2.0
        return jnp.where(inside, eps, rest), rest, jnp.where(inside, rest, eps)

    def observe_object(self, key: jax.Array, next_obj: MosObject, next_robot: MosRobot,
                       action: jax.Array) -> MosObjectObs:
        """One draw of the observation (see the module docstring) from four uniforms
        of one ``jax.random.uniform`` call: the event, the uniform cell, and the
        Gaussian noise by the Box-Muller transform (one random call keeps the
        compiled step small)."""
        a, b, _ = self.event_probs(next_obj, next_robot)
        u = jax.random.uniform(key, (4,))
        radius = jnp.sqrt(-2.0 * jnp.log1p(-u[2])) * self.sigma
        angle = 2.0 * jnp.pi * u[3]
        x, y = next_obj.cell % self.width, next_obj.cell // self.width
        zx = jnp.clip(jnp.round(x + radius * jnp.cos(angle)), 0, self.width - 1).astype(jnp.int32)
        zy = jnp.clip(jnp.round(y + radius * jnp.sin(angle)), 0, self.length - 1).astype(jnp.int32)
        uniform = jnp.minimum(jnp.floor(u[1] * self.num_cells), self.num_cells - 1).astype(jnp.int32)
        z = jnp.where(u[0] < a, zy * self.width + zx, jnp.where(u[0] < a + b, uniform, NULL))
        z = jnp.where(jnp.asarray(action, jnp.int32) == LOOK, z, NULL)
        return MosObjectObs(z.astype(jnp.int32), jnp.asarray(next_obj.found, bool))

    def _axis_prob(self, z: jax.Array, mu: jax.Array, n: int) -> jax.Array:
        """P(clip(round(mu + sigma * N(0, 1)), 0, n - 1) == z), computed on the
        tail that avoids cancellation."""
        zf, muf = z.astype(jnp.float32), mu.astype(jnp.float32)
        lo = jnp.where(z <= 0, -jnp.inf, zf - 0.5) - muf
        hi = jnp.where(z >= n - 1, jnp.inf, zf + 0.5) - muf
        s = jnp.asarray(self.sigma, jnp.float32)
        upper = ndtr(-lo / s) - ndtr(-hi / s)
        lower = ndtr(hi / s) - ndtr(lo / s)
        return jnp.clip(jnp.where(lo > 0, upper, lower), 0.0, 1.0)

    def object_obs_log_prob(self, z: MosObjectObs, next_obj: MosObject, next_robot: MosRobot,
                            action: jax.Array) -> jax.Array:
        a, b, c = self.event_probs(next_obj, next_robot)
        cell = jnp.asarray(z.cell, jnp.int32)
        zc = jnp.clip(cell, 0, self.num_cells - 1)
        x, y = next_obj.cell % self.width, next_obj.cell // self.width
        g = (self._axis_prob(zc % self.width, x, self.width)
             * self._axis_prob(zc // self.width, y, self.length))
        p_cell = a * g + b / self.num_cells
        on_grid = (cell >= 0) & (cell < self.num_cells)
        p_look = jnp.where(cell == NULL, c, jnp.where(on_grid, p_cell, 0.0))
        p = jnp.where(jnp.asarray(action, jnp.int32) == LOOK, p_look,
                      jnp.where(cell == NULL, 1.0, 0.0))
        p = jnp.where(jnp.asarray(z.found, bool) == jnp.asarray(next_obj.found, bool), p, 0.0)
        return jnp.log(p).astype(jnp.float32)

    # ----- exact observation keys, packed ------------------------------------------------
    def robot_obs_key(self, robot: MosRobot) -> jax.Array:
        """int32[1]: ``(((y * W + x) * 4 + direction) * 2 + last_look) * (n + 1) + finds``
        (exact: every field is bounded; a tree row is then 4 + n ints, not 5 + 2n)."""
        p = jnp.asarray(robot.pose, jnp.int32)
        finds = jnp.clip(jnp.asarray(robot.finds, jnp.int32), 0, self.n_targets)
        k = ((p[1] * self.width + p[0]) * 4 + p[2]) * 2 + jnp.asarray(robot.last_look, jnp.int32)
        return (k * (self.n_targets + 1) + finds)[None]

    def object_obs_key(self, z: MosObjectObs) -> jax.Array:
        """int32[1]: ``(cell + 1) * 2 + found`` (exact)."""
        return ((jnp.asarray(z.cell, jnp.int32) + 1) * 2 + jnp.asarray(z.found, jnp.int32))[None]

    # ----- reward, termination, legality ----------------------------------------------
    def reward(self, state: ObjectState, action: jax.Array, next_state: ObjectState) -> jax.Array:
        """pomdp-py's GoalRewardModel: move -2, LOOK -1, FIND +1000 when it finds a
        new target right after a LOOK, else -1000; 0 once every target was found."""
        check_action(action, self.num_actions)
        a = jnp.asarray(action, jnp.int32)
        found, found2 = state.objects.found, next_state.objects.found
        new = jnp.any(found2 & ~found)
        r_find = jnp.where(state.robot.last_look & new, self.find_reward, -self.find_reward)
        r = jnp.where(a < LOOK, -self.move_cost, jnp.where(a == LOOK, -self.look_cost, r_find))
        return jnp.where(jnp.all(found), 0.0, r).astype(jnp.float32)

    def is_terminal(self, state: ObjectState) -> jax.Array:
        """Every target found, or (``stop_after_finds``) ``n_targets`` FINDs made."""
        done = jnp.all(state.objects.found)
        if self.stop_after_finds:
            done = done | (state.robot.finds >= self.n_targets)
        return jnp.asarray(done, bool)

    def legal_actions(self, state: ObjectState) -> jax.Array:
        """bool[6]: moves that change the pose (pomdp-py's policy with the map),
        LOOK always, FIND only right after a LOOK."""
        _, ok = self.move_targets(jnp.asarray(state.robot.pose, jnp.int32))
        return jnp.concatenate([ok, jnp.ones((1,), bool),
                                jnp.asarray(state.robot.last_look, bool)[None]])

    def true_state(self) -> ObjectState:
        """The world's actual state: the robot at its start, targets at their cells."""
        return true_state(self)


def true_state(model: MosPOMDP) -> ObjectState:
    """The world's actual initial :class:`ObjectState` (for episodes; the agent's
    prior is :meth:`MosPOMDP.init_state`)."""
    cells = jnp.asarray(model.target_cells, jnp.int32)
    return ObjectState(model.init_robot(), MosObject(cells, jnp.zeros(cells.shape, bool)))


def environment(model: MosPOMDP) -> MosPOMDP:
    """The model as the environment: ``init_state`` is the world's true state."""
    return dataclasses.replace(_require_mos(model, "environment"), prior="world")


def agent(model: MosPOMDP) -> MosPOMDP:
    """The model as the agent knows it: a uniform prior over each target's cell."""
    return dataclasses.replace(_require_mos(model, "agent"), prior="uniform")


def _require_mos(model: Any, what: str) -> MosPOMDP:
    if not isinstance(model, MosPOMDP):
        raise TypeError(f"mos.{what}: expected a MosPOMDP (a multi-object search model), "
                        f"got {type(model).__name__}")
    return model


def _world(world: World | str) -> World:
    if isinstance(world, World):
        return world
    if isinstance(world, str) and "\n" not in world.strip() and world.strip().startswith("world"):
        return world_from_name(world.strip())
    return parse_world(world)


def make_mos(world: World | str = "world0", sensor: str | SensorConfig | None = None,
             sigma: float = 0.05, epsilon: float = 0.95, *, discount: float = 0.99,
             stop_after_finds: bool = True, move_cost: float = 2.0, look_cost: float = 1.0,
             find_reward: float = 1000.0) -> MosPOMDP:
    """Build a :class:`MosPOMDP`.

    Args:
      world: a :class:`World`, an example world's name (``world0`` .. ``world3``) or
        a world string (see :mod:`pomdpjax.envs.mos.world`).
      sensor: a sensor string or :class:`SensorConfig`; default the world string's
        own sensor line, else ``DEFAULT_SENSOR`` (laser fov 90, range 1-4,
        increment 0.5, no occlusion).
      sigma: >= 0, the observation noise (cells).  epsilon: in [0, 1].
      discount, stop_after_finds, move_cost, look_cost, find_reward: see
        :class:`MosPOMDP`.

    Raises:
      ValueError: naming the setting (bad world, sensor, sigma, epsilon, discount).
    """
    w = _world(world)
    cfg = parse_sensor(sensor if sensor is not None else (w.sensor or DEFAULT_SENSOR))
    if not 0.0 <= float(epsilon) <= 1.0:
        raise ValueError(f"make_mos: epsilon must be in [0, 1], got {float(epsilon):g}")
    if not float(sigma) >= 0.0:
        raise ValueError(f"make_mos: sigma must be >= 0, got {float(sigma):g}")
    mask = np.zeros(w.num_cells, bool)
    obstacles = np.array([w.cell_index(p) for p in w.obstacles], np.int32).reshape(-1)
    mask[obstacles] = True
    f32 = lambda v: device_array(float(v), np.float32)  # noqa: E731
    return MosPOMDP(
        obstacle_mask=device_array(mask, bool), obstacle_cells=device_array(obstacles, np.int32),
        target_cells=device_array([w.cell_index(p) for p in w.targets], np.int32),
        robot_start=device_array([w.robot[0], w.robot[1], 0], np.int32), fan=build_fan(cfg),
        sigma=f32(sigma), epsilon=f32(epsilon), move_cost=f32(move_cost),
        look_cost=f32(look_cost), find_reward=f32(find_reward), width=w.width,
        length=w.length, n_targets=w.num_targets, discount=float(discount),
        stop_after_finds=bool(stop_after_finds), world=w)


def make_random_mos(width: int = 10, length: int = 10, num_targets: int = 3,
                    num_obstacles: int = 10, *, seed: int = 0, **kwargs: Any) -> MosPOMDP:
    """:func:`make_mos` on pomdp-py's ``random_world(...)`` after ``random.seed(seed)``
    (registered as ``mos-{w}x{l}-{t}t-{o}o``)."""
    return make_mos(random_world(width, length, num_targets, num_obstacles, seed), **kwargs)
