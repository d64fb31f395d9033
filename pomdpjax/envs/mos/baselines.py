"""Baseline policies for multi-object search: greedy coverage and random.

:func:`greedy_policy` ("greedy coverage") reads an
:class:`~pomdpjax.beliefs.objects.ObjectHistograms` belief. Each step it

1. takes the objects that are probably not found yet (found-probability < 0.5)
   and, among them, the one whose cell marginal ``probs[:, :C] + probs[:, C:]``
   has the highest peak, counting only cells the robot can still bring into view;
2. takes as goal the most likely cell of that object (ties within a relative
   ``tie_tol`` go to the cell whose viewing pose is nearest);
3. if the goal is on a beam of the sensor from the robot's pose
   (``model.in_view(pose, goal, "on_beam")``, the cells Find marks): FIND when the
   last action was LOOK and the goal's probability is at least
   ``find_threshold``, else LOOK (again: a second LOOK confirms a detection, so a
   false one rarely costs a FIND's -1000; ``find_threshold=0`` FINDs after any
   LOOK);
4. else takes the first move of a shortest path to the nearest pose
   ``(x, y, direction)`` from which the goal is on a beam (a move sets the
   direction, so a turn costs a move).

With nothing left to search (every object probably found, or no goal reachable)
it LOOKs. Its actions are always legal: the moves it takes change the pose, and it
FINDs only right after a LOOK.

The map-dependent part is computed once on the host when the policy is built
(:func:`greedy_tables`: for each goal cell a breadth-first search over poses, all
goals at once in numpy); the per-step decision (:func:`greedy_action`) is a few
``jnp`` gathers and reductions: jit- and vmap-able, no Python loop.

:func:`random_legal_policy` draws uniformly among the legal actions of the robot
as last observed. (:func:`pomdpjax.policies.random_policy` masks with the robot
of a state sampled from the belief, which is stale unless the belief is updated
every step: ``random_policy(update_belief=True)``.)
"""
from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from pomdpjax.envs.mos.model import FIND, LOOK, MosPOMDP
from pomdpjax.models.specs import is_concrete
from pomdpjax.models.objects import ObjectState
from pomdpjax.policies import Planner, belief_update, legal_uniform_action
from pomdpjax.pytree import device_array, pytree_dataclass, static_field

__all__ = ["GreedyTables", "greedy_tables", "greedy_action", "greedy_policy",
           "random_legal_policy", "UNREACHABLE"]

#: ``GreedyTables.dist`` of a (goal, pose) pair with no path to a viewing pose.
UNREACHABLE = np.iinfo(np.int32).max // 2


@pytree_dataclass
class GreedyTables:
    """Host-computed tables of :func:`greedy_policy` for one map (``P = 4 * C``
    poses, pose index ``cell * 4 + direction``).

    Attributes:
      view: bool[P, C], cell ``c`` is on a beam from pose ``p``.
      dist: int32[C, P], moves from pose ``p`` to the nearest pose that has goal
        cell ``g`` on a beam (0: in view now; :data:`UNREACHABLE`: never, and for
        poses on obstacles).
      step: int32[C, P], the first move (0..3) of such a path; -1 where ``dist``
        is 0 or :data:`UNREACHABLE`.
      width, length: static, the grid's size.
    """

    view: jax.Array
    dist: jax.Array
    step: jax.Array
    width: int = static_field()
    length: int = static_field()


def _check_model(model: Any, what: str) -> MosPOMDP:
    if not isinstance(model, MosPOMDP):
        raise TypeError(f"{what}: model must be a MosPOMDP, got {type(model).__name__}")
    if not is_concrete(model.obstacle_mask) or np.ndim(model.obstacle_mask) != 1:
        raise ValueError(f"{what}: model must be one concrete MosPOMDP (not traced, not a "
                         f"stacked batch of worlds): its map is read on the host")
    return model


@jax.jit
def _moves_and_views(model: MosPOMDP, poses: jax.Array) -> tuple[jax.Array, ...]:
    """(int32[P, 4, 3] pose after each move, bool[P, 4] it moves, bool[P, C] on a beam)."""
    cells = jnp.arange(model.num_cells, dtype=jnp.int32)
    moved, ok = jax.vmap(model.move_targets)(poses)
    view = jax.vmap(lambda q: model.in_view(q, cells, "on_beam"))(poses)
    return moved, ok, view


def _pose_tables(model: MosPOMDP) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(free bool[P], succ int32[P, 4], ok bool[P, 4], view bool[P, C]) on the host,
    from the model's own ``move_targets`` and ``in_view``."""
    w, c = model.width, model.num_cells
    p = np.arange(4 * c)
    poses = jnp.asarray(np.stack([(p // 4) % w, (p // 4) // w, p % 4], axis=1), jnp.int32)
    moved, ok, view = (np.asarray(x) for x in _moves_and_views(model, poses))
    succ = ((moved[..., 1] * w + moved[..., 0]) * 4 + moved[..., 2]).astype(np.int32)
    free = ~np.asarray(model.obstacle_mask, bool)[p // 4]
    return free, succ, ok & free[:, None], view & free[:, None]


def greedy_tables(model: MosPOMDP) -> GreedyTables:
    """The :class:`GreedyTables` of ``model``'s map and sensor (numpy, on the host:
    unit-cost relaxation over the pose graph, all goal cells at once, until no
    distance changes; at most ``P`` sweeps of ``O(C * P)`` work).

    Raises:
      TypeError: ``model`` is not a :class:`MosPOMDP`.
      ValueError: ``model`` is traced or a stacked batch of worlds.
    """
    _check_model(model, "greedy_tables")
    free, succ, ok, view = _pose_tables(model)
    big = UNREACHABLE
    dist = np.where(view.T, 0, big).astype(np.int64)                 # [C, P]
    for _ in range(succ.shape[0]):
        cand = np.where(ok[None], dist[:, succ] + 1, big)            # [C, P, 4]
        new = np.where(free[None], np.minimum(dist, cand.min(axis=-1)), big)
        if np.array_equal(new, dist):
            break
        dist = new
    cand = np.where(ok[None], dist[:, succ] + 1, big)
    step = np.where((dist > 0) & (dist < big), cand.argmin(axis=-1), -1)
    return GreedyTables(device_array(view, bool), device_array(dist.astype(np.int32), np.int32),
                        device_array(step.astype(np.int32), np.int32), model.width, model.length)


def greedy_action(tables: GreedyTables, probs: jax.Array, pose: jax.Array,
                  last_look: jax.Array, tie_tol: float = 1e-3,
                  find_threshold: float = 0.99) -> jax.Array:
    """The greedy-coverage action (int32 in 0..5; see the module docstring).

    Args:
      tables: :func:`greedy_tables` of the map.
      probs: float32[n, 2C], an :class:`ObjectHistograms` belief's ``probs``
        (index ``found * C + cell``).
      pose: int32[3] ``(x, y, direction)``; last_look: bool, the last action was LOOK.
      tie_tol: cells whose probability is within this relative tolerance of the
        best are ties, broken by distance.
      find_threshold: the goal's probability needed to FIND after a LOOK.
    """
    c = tables.width * tables.length
    pose = jnp.asarray(pose, jnp.int32)
    p = (pose[1] * tables.width + pose[0]) * 4 + pose[2]
    marg = probs[:, :c] + probs[:, c:]                               # [n, C]
    unfound = jnp.sum(probs[:, c:], axis=1) < 0.5                    # [n]
    d = tables.dist[:, p]                                            # [C]
    masked = jnp.where((d < UNREACHABLE)[None], marg, 0.0)
    peak = jnp.where(unfound, masked.max(axis=1), -1.0)
    m = masked[jnp.argmax(peak)]
    near = m >= (1.0 - tie_tol) * m.max()
    goal = jnp.argmin(jnp.where(near, d, UNREACHABLE))
    seen = tables.view[p, goal]
    sure = jnp.asarray(last_look, bool) & (m[goal] >= find_threshold)
    act = jnp.where(seen, jnp.where(sure, FIND, LOOK), tables.step[goal, p])
    nothing = (peak.max() <= 0.0) | (~seen & (act < 0))
    return jnp.where(nothing, LOOK, act).astype(jnp.int32)


def greedy_policy(model: MosPOMDP, tie_tol: float = 1e-3,
                  find_threshold: float = 0.99) -> Planner:
    """The greedy-coverage :class:`~pomdpjax.policies.Planner` for ``model``'s map.

    The belief must be an :class:`~pomdpjax.beliefs.objects.ObjectHistograms`;
    it is updated by ``belief.update`` each step, the planner state is ``()``.
    The tables are built here, once (:func:`greedy_tables`); ``plan`` refuses an
    agent model of another grid size (``ValueError``).

    With a weak sensor (``epsilon`` near 0.5) a goal's probability may hover
    below ``find_threshold``: the policy then LOOKs until it leaves the goal.

    Raises:
      TypeError: ``model`` is not a :class:`MosPOMDP`.
      ValueError: ``model`` is traced or a stacked batch, ``tie_tol`` is not in
        [0, 1), or ``find_threshold`` not in [0, 1].
    """
    if not 0.0 <= float(tie_tol) < 1.0:
        raise ValueError(f"greedy_policy: tie_tol must be in [0, 1), got {tie_tol!r}")
    if not 0.0 <= float(find_threshold) <= 1.0:
        raise ValueError(f"greedy_policy: find_threshold must be in [0, 1], got "
                         f"{find_threshold!r}")
    tables = greedy_tables(model)
    size = (model.width, model.length)

    def init(key, agent_model, belief):
        del key
        _check_plan_args(agent_model, belief, size)
        return ()

    def plan(key, agent_model, belief, state):
        del key
        _check_plan_args(agent_model, belief, size)
        a = greedy_action(tables, belief.probs, belief.robot.pose, belief.robot.last_look,
                          float(tie_tol), float(find_threshold))
        return a, state, {}

    return Planner(init, plan, belief_update, "greedy")


def _check_plan_args(agent_model: Any, belief: Any, size: tuple[int, int]) -> None:
    from pomdpjax.beliefs.objects import ObjectHistograms

    if not isinstance(belief, ObjectHistograms):
        raise TypeError(f"greedy_policy: belief must be an ObjectHistograms, got "
                        f"{type(belief).__name__}")
    got = (getattr(agent_model, "width", None), getattr(agent_model, "length", None))
    if got != size:
        raise ValueError(f"greedy_policy: the agent model's grid is {got[0]}x{got[1]}, but the "
                         f"policy was built for {size[0]}x{size[1]}")
    if belief.probs.shape[-1] != 2 * size[0] * size[1]:
        raise ValueError(f"greedy_policy: belief.probs must have {2 * size[0] * size[1]} "
                         f"columns (2 * cells), got shape {belief.probs.shape}")


def random_legal_policy(update_belief: bool = False) -> Planner:
    """Uniform over the legal actions of the robot as last observed.

    :func:`pomdpjax.policies.random_policy` draws from ``legal_actions`` of a
    state sampled from the belief, whose robot is only current when the belief is
    updated (``random_policy(update_belief=True)``, a Bayes update per step).
    This policy keeps the observed robot as its planner state instead, so its
    actions are legal without updating the belief.

    Args:
      update_belief: also update the belief each step (for pictures of it).
    """

    def init(key, model, belief):
        del key, model
        return belief.robot

    def plan(key, model, belief, robot):
        k_s, k_a = jax.random.split(key)
        mask = model.legal_actions(ObjectState(robot, belief.sample(k_s).objects))
        return legal_uniform_action(k_a, mask), robot, {}

    def update(key, model, belief, robot, action, observation):
        if update_belief:
            belief = belief.update(key, model, action, observation)
        return belief, observation.robot

    return Planner(init, plan, update, "random-legal")
