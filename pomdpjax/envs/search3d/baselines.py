"""Baseline policies for 3D object search: greedy coverage and random.

:func:`greedy_policy` reads an :class:`~pomdpjax.beliefs.objects.ObjectHistograms`
belief. Each step it

1. DETECTs when some probably-unfound target (found-probability < 0.5) has at
   least ``find_threshold`` of its voxel marginal in view of the robot's camera;
2. else keeps its goal while that is still among the voxels of highest marginal over
   the unfound targets (ties within a relative ``1e-3``; voxels marked unreachable
   skipped), or takes the one of those nearest the robot in Manhattan distance (its
   own voxel counting as 2: step off, look back);
3. finds the goal's straight viewing poses: the free voxels ``goal - s * DIRECTIONS[d]``
   (``s >= 1``) from which camera direction ``d`` has the goal in view (frustum and
   occlusion: the model's own test);
4. at such a voxel: LOOKs along ``d`` (the current direction first); elsewhere:
   takes the first move of a shortest path (a breadth-first distance field over the
   free voxels, ``lax.while_loop``) to the nearest one. A goal none of whose viewing
   voxels is reachable is marked unreachable (the planner state, bool[C]) and the
   step LOOKs along the current direction.

Every step is ``jnp`` (jit- and vmap-able): no host tables, so it works for any
grid size. Its actions are always legal. :func:`greedy_tables` tabulates steps 3-4
for every goal at once (``O(C^2)`` memory, one distance field per goal): with
them, :func:`greedy_action` gives the same action at ``O(C)`` a call, which a
tree search's action prior (many calls on one world) needs.

:func:`random_legal_policy` is :func:`pomdpjax.envs.mos.baselines.random_legal_policy`
(uniform over the legal actions of the robot as last observed; model-agnostic).

:func:`smart_rollout` is a rollout policy for tree search (``rollout_policy``; the
registry's domain-knowledge hook, ``eval --rollout knowledge``): on the simulated
state it DETECTs when an unfound target is in view, else picks uniformly among the
legal moves and looks, so rollouts never pay for a DETECT that finds nothing.
"""
from __future__ import annotations

import math
from typing import Any

import chex
import jax
import jax.numpy as jnp
import numpy as np

from pomdpjax.envs.mos.baselines import random_legal_policy
from pomdpjax.envs.search3d import camera
from pomdpjax.envs.search3d.model import DETECT, Search3DPOMDP, Search3DRobot
from pomdpjax.models.specs import is_concrete
from pomdpjax.policies import Planner, belief_update
from pomdpjax.pytree import pytree_dataclass

__all__ = ["greedy_action", "greedy_tables", "GreedyTables", "view_table", "greedy_policy",
           "distance_field", "random_legal_policy", "smart_rollout", "knowledge"]


def distance_field(free: jax.Array, sources: jax.Array, n: int) -> jax.Array:
    """int32[C]: moves (6-neighbour, through free voxels) from each voxel to the
    nearest source voxel; ``C + 1`` where none is reachable (and on obstacles).

    Args:
      free, sources: bool[C] by flat index.  n: static grid size.
    """
    big = n ** 3 + 1
    free3 = free.reshape(n, n, n)
    d0 = jnp.where(sources.reshape(n, n, n) & free3, 0, big).astype(jnp.int32)

    def body(carry):
        d, _ = carry
        p = jnp.pad(d, 1, constant_values=big)
        nb = jnp.minimum(jnp.minimum(jnp.minimum(p[2:, 1:-1, 1:-1], p[:-2, 1:-1, 1:-1]),
                                     jnp.minimum(p[1:-1, 2:, 1:-1], p[1:-1, :-2, 1:-1])),
                         jnp.minimum(p[1:-1, 1:-1, 2:], p[1:-1, 1:-1, :-2]))
        d2 = jnp.where(free3, jnp.minimum(d, jnp.minimum(nb, big - 1) + 1), big)
        return d2, jnp.any(d2 != d)

    d, _ = jax.lax.while_loop(lambda c: c[1], body, (d0, jnp.asarray(True)))
    return d.reshape(-1)


def _viewing_poses(model: Search3DPOMDP, goal: jax.Array, reach: int):
    """(int32[6, S, 3] positions, bool[6, S] valid) of the goal's straight views."""
    g = camera.voxel_coords(goal, model.n)
    s = jnp.arange(1, reach + 1, dtype=jnp.int32)
    dirs = jnp.asarray(camera.DIRECTIONS)
    pos = g[None, None, :] - s[None, :, None] * dirs[:, None, :]          # [6, S, 3]
    inside = jnp.all((pos >= 0) & (pos < model.n), axis=-1)
    pc = jnp.clip(pos, 0, model.n - 1)
    free = ~model.obstacle_mask[camera.voxel_index(pc, model.n)]
    d = jnp.broadcast_to(jnp.arange(6, dtype=jnp.int32)[:, None], (6, reach))
    sees = jax.vmap(jax.vmap(lambda p, di: model.visible(p, di, goal)))(pc, d)
    return pc, inside & free & sees


@pytree_dataclass
class GreedyTables:
    """Steps 3-4 of the greedy policy for every goal of one world (:func:`greedy_tables`).

    Attributes:
      dist: int32[C, C], row ``goal``: :func:`distance_field` to the goal's straight
        viewing poses (``C + 1``: none reachable).
      dirs: uint8[C, C], row ``goal``, column ``voxel``: bit ``d`` set when the pose
        ``(voxel, d)`` is one of the goal's straight views.
      views: bool[6 C, C], :func:`view_table`: the view mask of every pose.
    """

    dist: jax.Array
    dirs: jax.Array
    views: jax.Array


def view_table(model: Search3DPOMDP) -> jax.Array:
    """bool[6 C, C]: row ``voxel(pos) * 6 + direction`` is ``model.view_mask`` of that
    pose (frustum and occlusion)."""
    c = model.num_voxels
    pose = jnp.arange(6 * c, dtype=jnp.int32)
    pos = camera.voxel_coords(pose // 6, model.n)
    return jax.vmap(lambda p, d: model.view_mask(Search3DRobot(p, d)))(pos, pose % 6)


def greedy_tables(model: Search3DPOMDP, reach: int, batch_size: int = 64) -> GreedyTables:
    """The :class:`GreedyTables` of ``model`` (the straight views up to ``reach``
    voxels, static), ``batch_size`` goals at a time (``lax.map``)."""
    c, n = model.num_voxels, model.n
    free = ~model.obstacle_mask

    def one(goal):
        pos, ok = _viewing_poses(model, goal, reach)                       # [6, S, 3], [6, S]
        idx = camera.voxel_index(pos, n)                                    # [6, S]
        per_dir = jax.vmap(lambda i, o: jnp.zeros((c,), jnp.int32).at[i].max(o.astype(jnp.int32)))(
            idx, ok)                                                        # [6, C]
        bits = jnp.sum(per_dir << jnp.arange(6, dtype=jnp.int32)[:, None], axis=0)
        return distance_field(free, jnp.any(per_dir > 0, axis=0), n), bits.astype(jnp.uint8)

    dist, dirs = jax.lax.map(one, jnp.arange(c, dtype=jnp.int32), batch_size=batch_size)
    return GreedyTables(dist, dirs, view_table(model))


def greedy_action(model: Search3DPOMDP, probs: jax.Array, robot: Search3DRobot,
                  state: tuple[jax.Array, jax.Array], reach: int, find_threshold: float = 0.99,
                  tie_tol: float = 1e-3, tables: GreedyTables | None = None,
                  ) -> tuple[jax.Array, tuple[jax.Array, jax.Array]]:
    """(int32 action, the next planner state); see the module docstring.

    Args:
      model: the agent's model.  probs: float32[k, 2C] (index ``found * C + voxel``).
      robot: the robot as last observed.  state: ``(goal int32, unreachable bool[C])``,
        the goal being pursued (-1: none) and the goals given up.
      reach: static, the longest straight view tried (voxels).
      find_threshold: the in-view probability needed to DETECT.
      tie_tol: goals within this relative tolerance of the best are ties, broken by
        the Manhattan distance from the robot.
      tables: :func:`greedy_tables` of ``model`` at the same ``reach`` (the same
        action, without a distance field per call); ``None``: computed for the goal.
    """
    c = model.num_voxels
    chex.assert_rank(probs, 2)
    chex.assert_axis_dimension(probs, 1, 2 * c)
    goal, unreachable = state
    marg = probs[:, :c] + probs[:, c:]
    unfound = jnp.sum(probs[:, c:], axis=1) < 0.5
    here = camera.voxel_index(robot.pos, model.n)
    view = model.view_mask(robot) if tables is None else tables.views[here * 6 + robot.direction]
    seen = jnp.sum(marg * view[None, :], axis=1)
    detect = jnp.any(unfound & (seen >= find_threshold))
    score = jnp.max(jnp.where(unfound[:, None] & ~unreachable[None, :], marg, -1.0), axis=0)
    best = jnp.max(score)
    near = (score >= (1.0 - tie_tol) * best) & (score > 0.0)
    manhattan = jnp.sum(jnp.abs(camera.voxel_coords(jnp.arange(c), model.n) - robot.pos), axis=-1)
    manhattan = jnp.where(manhattan == 0, 2, manhattan)       # its own voxel: step off, look back
    keep = (goal >= 0) & near[jnp.clip(goal, 0, c - 1)]
    goal = jnp.where(keep, goal, jnp.argmin(jnp.where(near, manhattan, 3 * model.n))).astype(jnp.int32)
    has_goal = best > 0.0
    if tables is None:
        pos, ok = _viewing_poses(model, goal, reach)
        src = jnp.zeros((c,), jnp.int32).at[camera.voxel_index(pos, model.n).reshape(-1)].max(
            ok.reshape(-1).astype(jnp.int32)) > 0
        dist = distance_field(~model.obstacle_mask, src, model.n)
        dirs_here = jnp.any(ok & jnp.all(pos == robot.pos, axis=-1), axis=1)   # [6]
    else:
        dist = tables.dist[goal]
        bits = tables.dirs[goal, here].astype(jnp.int32)
        dirs_here = ((bits >> jnp.arange(6, dtype=jnp.int32)) & 1) > 0
    look_d = jnp.where(dirs_here[robot.direction], robot.direction, jnp.argmax(dirs_here))
    moved, move_ok = model.move_targets(robot.pos)
    step = jnp.argmin(jnp.where(move_ok, dist[camera.voxel_index(moved, model.n)], c + 2))
    lost = has_goal & (dist[here] > c)
    act = jnp.where(dist[here] == 0, 6 + look_d, step)
    act = jnp.where(lost | ~has_goal, 6 + robot.direction, act)
    act = jnp.where(detect, DETECT, act)
    unreachable = unreachable | (jnp.arange(c) == goal) & lost & ~detect
    return act.astype(jnp.int32), (jnp.where(lost, -1, goal).astype(jnp.int32), unreachable)


def greedy_policy(model: Search3DPOMDP, find_threshold: float = 0.99) -> Planner:
    """The greedy-coverage :class:`~pomdpjax.policies.Planner` (see the module
    docstring). The belief must be an :class:`~pomdpjax.beliefs.objects.ObjectHistograms`
    of ``model``'s grid; the planner state is ``(goal int32, unreachable bool[C])``.

    Raises:
      TypeError: ``model`` is not a :class:`Search3DPOMDP`.
      ValueError: ``model`` is traced, or ``find_threshold`` is not in [0, 1].
    """
    if not isinstance(model, Search3DPOMDP):
        raise TypeError(f"greedy_policy: model must be a Search3DPOMDP, got {type(model).__name__}")
    if not is_concrete(model.far):
        raise ValueError("greedy_policy: model must be concrete (its far plane sets the view length)")
    if not 0.0 <= float(find_threshold) <= 1.0:
        raise ValueError(f"greedy_policy: find_threshold must be in [0, 1], got {find_threshold!r}")
    reach = max(1, min(model.n - 1, math.ceil(float(np.asarray(model.far)))))
    n, thr = model.n, float(find_threshold)

    def init(key, agent_model, belief):
        del key
        _check_plan_args(agent_model, belief, n)
        return jnp.int32(-1), jnp.zeros((n ** 3,), bool)

    def plan(key, agent_model, belief, state):
        del key
        _check_plan_args(agent_model, belief, n)
        a, state = greedy_action(agent_model, belief.probs, belief.robot, state, reach, thr)
        return a, state, {}

    return Planner(init, plan, belief_update, "search3d-greedy")


def _check_plan_args(agent_model: Any, belief: Any, n: int) -> None:
    from pomdpjax.beliefs.objects import ObjectHistograms

    if not isinstance(belief, ObjectHistograms):
        raise TypeError(f"greedy_policy: belief must be an ObjectHistograms, got {type(belief).__name__}")
    if getattr(agent_model, "n", None) != n:
        raise ValueError(f"greedy_policy: the agent model's grid is {getattr(agent_model, 'n', None)}, "
                         f"but the policy was built for n={n}")
    if belief.probs.shape[-1] != 2 * n ** 3:
        raise ValueError(f"greedy_policy: belief.probs must have {2 * n ** 3} columns (2 * voxels), "
                         f"got shape {belief.probs.shape}")


def smart_rollout(model: Search3DPOMDP):
    """``(key, state) -> int32``: DETECT when an unfound target of ``state`` is in
    view of its camera, else uniform over the legal moves and looks (see the module
    docstring), for a tree search's ``rollout_policy``.

    Raises:
      TypeError: ``model`` is not a :class:`Search3DPOMDP`.
    """
    from pomdpjax.policies import legal_uniform_action

    if not isinstance(model, Search3DPOMDP):
        raise TypeError(f"smart_rollout: model must be a Search3DPOMDP, got {type(model).__name__}")

    def policy(key, state):
        seen = model.in_view(state.robot, state.objects.voxel) & ~state.objects.found
        legal = model.legal_actions(state).at[DETECT].set(False)
        return jnp.where(seen.any(), DETECT, legal_uniform_action(key, legal)).astype(jnp.int32)

    return policy


def knowledge(model: Search3DPOMDP) -> tuple[Search3DPOMDP, Any]:
    """The registry's domain-knowledge hook: ``(agent model, smart_rollout)``; the
    agent plans on the model with its uniform prior."""
    from pomdpjax.envs.search3d.model import agent

    if not isinstance(model, Search3DPOMDP):
        raise TypeError(f"knowledge: model must be a Search3DPOMDP, got {type(model).__name__}")
    a = agent(model)
    return a, smart_rollout(a)
