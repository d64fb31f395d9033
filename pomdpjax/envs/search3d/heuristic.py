"""A heuristic leaf value for tree search on 3D object search, and the PO-UCT
planner that uses it.

:func:`view_moves` is the fewest unit moves that bring a voxel into the camera's
frustum, per camera direction, ignoring obstacles (no occlusion, no blocked
paths): for direction ``d`` (axis ``a``, sign ``s_d``) and a target at offset
``o = target - robot``, a viewing pose at depth ``t`` (``near < t < far``,
``1 <= t <= n - 1``) needs ``|s_d o_a - t|`` moves along the axis and
``max(0, |o_j| - L(t))`` along each lateral axis ``j``, where
``L(t) = ceil(t tan(fov / 2)) - 1`` is the largest lateral offset inside the
frustum at depth ``t``; depths whose pose would leave the grid are skipped.

:func:`heuristic_value` scores a (sampled) state as if the robot knew where the
targets are: each unfound target ``i`` needs ``m_i`` moves (the minimum of
:func:`view_moves` over the directions), one LOOK (``look_first=True``: the
agent has to observe a target before it may DETECT it safely), and one DETECT.
Taking the targets nearest first, the ``j``-th (from 0) is detected at step
``T_j = m_(j) + look + j`` (each earlier target costs its own DETECT; the moves
are the lower bound from the robot's pose, not a tour), so the value is::

    sum_j find_reward * gamma ** T_j  -  (move_cost * m_(0) + look_cost)

(the cost term: the path to the nearest target only; 0 when every target is
found). With ``horizon="steps_left"`` only the detections with ``T_j <
steps_left`` count (the finite-horizon value); the default ``horizon=None``
ignores ``steps_left``, so a leaf deep in the tree still sees targets further
away than the search's depth. Pure ``jnp``: jit- and vmap-able, no loops, no
host tables; cost ``O(k * 6 * n)`` per call.

:func:`heuristic_leaf` is it as a :data:`~pomdpjax.solvers.tree.LeafEvaluation`
(it reads the model the search runs on, so a ``vmap`` over worlds works), and
:func:`heuristic_pouct` a PO-UCT planner with it in place of rollouts.

:func:`coverage_pouct` is the belief-aware planner. It searches on
:class:`ViewTracking` (states :class:`TrackedState`: the model's state and the
voxels ``viewed`` by the simulated path's LOOKs) and values a leaf with
:func:`coverage_value`: a target whose voxel the node knows
(:func:`known_targets`: seen on the path, or more than half of the root belief)
is found at step ``look_moves`` (moves + one LOOK); each other target searches
the root belief's marginals off ``viewed``, renormalised: the candidate voxels
(free, not viewed, some pose sees them) are ranked by ``look_moves`` (ties: more
mass first) and the ``j``-th is seen at step ``look_moves + j * rate``, so a LOOK
that rules voxels out brings every later one sooner, and a move towards the mass
brings it nearer. New nodes get an action prior (:func:`greedy_prior`): DETECT
starts at ``-find_reward`` with 10 visits unless a known unfound target is in
view (:func:`detect_prior`), and the greedy-coverage action on the node's belief
(:func:`node_probs`: the root marginals off ``viewed``, known and found targets
at their voxels) starts with 200 visits at the node's leaf value. With at most
:data:`TABLE_VOXELS` voxels the view masks and ``look_moves`` of every pose are
tabulated once an episode, by the planner's ``init``, and kept in its state
(``O(C^2)``; :func:`look_moves_table`, which honours a model's
``view_blocked``: ``O(C^3)``), with the greedy action's distance fields
(:func:`~pomdpjax.envs.search3d.baselines.greedy_tables`), so a node's prior costs
``O(C)``.
"""
from __future__ import annotations

import dataclasses
import math
from typing import Any

import chex
import jax
import jax.numpy as jnp
import numpy as np

from pomdpjax.envs.search3d import camera
from pomdpjax.envs.search3d.baselines import greedy_action, greedy_tables, view_table
from pomdpjax.envs.search3d.model import MOVES, NUM_ACTIONS, Search3DPOMDP
from pomdpjax.models.objects import ObjectState
from pomdpjax.models.protocol import Step
from pomdpjax.policies import Planner
from pomdpjax.pytree import pytree_dataclass
from pomdpjax.solvers.tree import LeafEvaluation, TreeSearchConfig

__all__ = ["view_moves", "heuristic_value", "heuristic_leaf", "heuristic_pouct", "TrackedState",
           "ViewTracking", "voxels_per_look", "coverage_value", "coverage_pouct", "view_table",
           "look_moves", "look_moves_table", "known_targets", "detect_prior", "TABLE_VOXELS", "node_probs",
           "greedy_prior"]

_HORIZONS = (None, "steps_left")

#: coverage_pouct precomputes its view and move tables (O(C^2) each) up to this many voxels.
TABLE_VOXELS = 512


def view_moves(model: Search3DPOMDP, pos: jax.Array, voxel: jax.Array) -> jax.Array:
    """int32[6]: per camera direction, the fewest unit moves (obstacles ignored)
    from ``pos`` (int32[3]) to a voxel from which ``voxel`` (int32 flat index) is
    in the frustum looking that way; ``n ** 3`` when no depth fits in the grid
    (see the module docstring). Moves of 0 at the robot's direction: in view now
    (up to occlusion)."""
    chex.assert_shape(pos, (3,))
    chex.assert_rank(voxel, 0)
    n = model.n
    dirs = jnp.asarray(camera.DIRECTIONS)                               # [6, 3]
    v = camera.voxel_coords(voxel, n)
    off = v - jnp.asarray(pos, jnp.int32)                               # [3]
    depth_now = dirs @ off                                              # [6]
    lateral = jnp.abs(off[None, :] * (1 - jnp.abs(dirs)))               # [6, 3], 0 on the axis
    t = jnp.arange(1, n, dtype=jnp.int32)                               # [S] candidate depths
    tf = t.astype(jnp.float32)
    allow = (jnp.ceil(tf * model.tan_half_fov) - 1.0).astype(jnp.int32)  # [S] L(t)
    side = jnp.sum(jnp.maximum(lateral[:, None, :] - allow[None, :, None], 0), axis=-1)
    axial = jnp.abs(depth_now[:, None] - t[None, :])                    # [6, S]
    cam_axis = jnp.sum(v[None, :] * jnp.abs(dirs), axis=-1)              # target's axis coord
    sign = jnp.sum(dirs, axis=-1)                                       # +1 / -1 per direction
    cam = cam_axis[:, None] - sign[:, None] * t[None, :]                # the pose's axis coord
    ok = (tf > model.near) & (tf < model.far)
    ok = ok[None, :] & (cam >= 0) & (cam < n)
    moves = jnp.where(ok, axial + side, n ** 3)
    return jnp.min(moves, axis=-1).astype(jnp.int32)


def heuristic_value(model: Search3DPOMDP, state: ObjectState, steps_left: jax.Array | None = None,
                    gamma: float | None = None, *, look_first: bool = True,
                    horizon: str | None = None) -> jax.Array:
    """float32: the heuristic value of ``state`` (see the module docstring).

    Args:
      model: the agent's :class:`Search3DPOMDP` (its ``n``, far, near, fov and rewards).
      state: an :class:`~pomdpjax.models.objects.ObjectState` of it (robot ``pos``
        int32[3], ``direction``; objects ``voxel`` int32[k], ``found`` bool[k]).
      steps_left: int32, the steps the search has left (read when
        ``horizon="steps_left"``).
      gamma: the discount; ``None``: the model's.
      look_first: count one LOOK before each target's DETECT, also when the target
        is in view already (``False``: a target in view of the current direction is
        worth ``find_reward`` now).
      horizon: ``None`` (ignore ``steps_left``) or ``"steps_left"``.
    """
    robot, objs = state.robot, state.objects
    k = model.n_targets
    chex.assert_shape(robot.pos, (3,))
    chex.assert_shape(objs.voxel, (k,))
    chex.assert_shape(objs.found, (k,))
    g = float(model.discount if gamma is None else gamma)
    per_dir = jax.vmap(lambda u: view_moves(model, robot.pos, u))(jnp.asarray(objs.voxel, jnp.int32))
    m = jnp.min(per_dir, axis=-1)                                        # [k]
    if look_first:
        look = jnp.ones((k,), jnp.int32)
    else:
        facing = per_dir[:, jnp.clip(robot.direction, 0, 5)] == 0
        look = jnp.where(facing, 0, 1).astype(jnp.int32)
    unreachable = m >= model.n ** 3
    t = jnp.where(objs.found | unreachable, jnp.iinfo(jnp.int32).max // 2, m + look)
    order = jnp.sort(t)
    steps = order + jnp.arange(k, dtype=jnp.int32)                       # T_j
    live = order < jnp.iinfo(jnp.int32).max // 2
    if horizon == "steps_left":
        live = live & (steps < jnp.asarray(steps_left, jnp.int32))
    gains = jnp.where(live, model.find_reward * jnp.power(g, steps.astype(jnp.float32)), 0.0)
    first = jnp.argmin(t)
    cost = jnp.where(live[0], model.move_cost * m[first].astype(jnp.float32)
                     + model.look_cost * look[first].astype(jnp.float32), 0.0)
    return (jnp.sum(gains) - cost).astype(jnp.float32)


def heuristic_leaf(*, look_first: bool = True, horizon: str | None = None) -> LeafEvaluation:
    """:func:`heuristic_value` as a tree search's leaf evaluation ``(key, model,
    state, steps_left, gamma) -> float32`` (no rollout, no key), on the model the
    search runs on.

    Raises:
      ValueError: ``horizon`` is not ``None`` or ``"steps_left"``.
    """
    if horizon not in _HORIZONS:
        raise ValueError(f"heuristic_leaf: horizon must be None or 'steps_left', got {horizon!r}")
    look_first = bool(look_first)

    def leaf(key, model, state, steps_left, gamma):
        del key
        if not isinstance(model, Search3DPOMDP):
            raise TypeError(f"heuristic_leaf: the search's model must be a Search3DPOMDP, "
                            f"got {type(model).__name__}")
        return heuristic_value(model, state, steps_left, gamma, look_first=look_first,
                               horizon=horizon)

    return leaf


def heuristic_pouct(num_sims: int = 400, max_depth: int = 10, exploration_const: float = 1000.0,
                    discount: float | None = None, *, reuse_tree: bool = True,
                    look_first: bool = True, horizon: str | None = None,
                    **settings: Any) -> Planner:
    """PO-UCT (:func:`pomdpjax.solvers.pouct.pouct_from_config`) with
    :func:`heuristic_leaf` in place of rollouts, named ``"pouct-heuristic"``.
    ``settings``: the other :class:`~pomdpjax.solvers.tree.TreeSearchConfig`
    fields (``action_prior``, ``max_obs``, ...; not ``rollout_policy``).

    Raises:
      ValueError: a bad setting (naming it).
    """
    from pomdpjax.solvers.pouct import pouct_from_config

    if "rollout_policy" in settings:
        raise ValueError("heuristic_pouct: rollout_policy is not used (the leaf is the heuristic)")
    if not (isinstance(exploration_const, (int, float, np.floating))
            and math.isfinite(float(exploration_const))):
        raise ValueError(f"heuristic_pouct: exploration_const must be a finite number, "
                         f"got {exploration_const!r}")
    cfg = TreeSearchConfig(num_sims=num_sims, max_depth=max_depth, discount=discount,
                           exploration_const=float(exploration_const), reuse_tree=reuse_tree,
                           **settings)
    return pouct_from_config(cfg, "pouct-heuristic",
                             leaf=heuristic_leaf(look_first=look_first, horizon=horizon))


# ----------------------------------------------------------------------------------
# the belief-aware coverage leaf: the search tracks what its path has viewed
# ----------------------------------------------------------------------------------
@pytree_dataclass
class TrackedState:
    """A search state: the model's ``state`` and ``viewed`` bool[C], the voxels in
    view of some LOOK on the simulated path since the search's root."""

    state: ObjectState
    viewed: jax.Array


@pytree_dataclass
class ViewTracking:
    """The planning model of :func:`coverage_pouct`: ``model``'s dynamics,
    observations, rewards and keys on :class:`TrackedState`, with ``viewed``
    or-ed with the camera's view after every LOOK."""

    model: Search3DPOMDP
    view_table: jax.Array | None = None

    num_actions = NUM_ACTIONS

    @property
    def discount(self) -> float:
        return self.model.discount

    def wrap(self, state: ObjectState) -> TrackedState:
        return TrackedState(state, jnp.zeros((self.model.num_voxels,), bool))

    def init_state(self, key: jax.Array) -> TrackedState:
        return self.wrap(self.model.init_state(key))

    def step(self, key: jax.Array, state: TrackedState, action: jax.Array) -> Step:
        out = self.model.step(key, state.state, action)
        a = jnp.asarray(action, jnp.int32)
        look = (a >= 6) & (a < 12)
        robot = out.next_state.robot
        if self.view_table is None:
            seen = self.model.view_mask(robot)
        else:
            pose = camera.voxel_index(robot.pos, self.model.n) * 6 + robot.direction
            seen = self.view_table[pose]
        viewed = state.viewed | (look & seen)
        return Step(TrackedState(out.next_state, viewed), out.observation, out.reward, out.done)

    def obs_key(self, observation: Any) -> jax.Array:
        return self.model.obs_key(observation)

    def legal_actions(self, state: TrackedState) -> jax.Array:
        return self.model.legal_actions(state.state)

    def is_terminal(self, state: TrackedState) -> jax.Array:
        return self.model.is_terminal(state.state)


def look_moves(model: Search3DPOMDP, pos: jax.Array) -> jax.Array:
    """int32[C]: per voxel, the fewest moves from ``pos`` (int32[3]) to view it plus
    one LOOK (:func:`view_moves`' minimum + 1; ``n ** 3 + 1``: no view fits)."""
    return jnp.min(jax.vmap(lambda u: view_moves(model, pos, u))(
        jnp.arange(model.num_voxels, dtype=jnp.int32)), axis=-1) + 1


def look_moves_table(model: Search3DPOMDP, views: jax.Array | None = None) -> jax.Array:
    """int32[C, C]: row the robot's voxel, column a target voxel: :func:`look_moves`.

    Without ``model.view_blocked`` each row is :func:`look_moves` (frustum only).
    With it, a voxel counts as viewable only from the poses whose view mask holds it
    (``views``: :func:`view_table`, computed when ``None``): the fewest moves
    (Manhattan, obstacles ignored) to a free voxel with such a pose, plus one LOOK,
    so a voxel that the scene hides from nearby poses is not valued as near.
    """
    c, n = model.num_voxels, model.n
    coords = camera.voxel_coords(jnp.arange(c, dtype=jnp.int32), n)       # [C, 3]
    if model.view_blocked is None:
        return jax.vmap(lambda p: look_moves(model, p))(coords)
    views = view_table(model) if views is None else views
    chex.assert_shape(views, (6 * c, c))
    seen_from = views.reshape(c, 6, c).any(axis=1) & ~model.obstacle_mask[:, None]
    big = n ** 3
    cost = jnp.where(seen_from, 0, big).astype(jnp.int32)                 # [pose voxel, v]
    dist = jnp.sum(jnp.abs(coords[:, None, :] - coords[None, :, :]), -1).astype(jnp.int32)
    best = jax.lax.map(lambda d: jnp.min(d[:, None] + cost, axis=0), dist)  # [C, C]
    return jnp.minimum(best, big) + 1


def voxels_per_look(model: Search3DPOMDP) -> jax.Array:
    """float32: voxels in an unobstructed frustum, ``sum_t (2 L(t) + 1) ** 2`` over the
    depths ``near < t < far``, ``1 <= t <= n - 1`` (at least 1)."""
    t = jnp.arange(1, model.n, dtype=jnp.float32)
    allow = jnp.ceil(t * model.tan_half_fov) - 1.0
    ok = (t > model.near) & (t < model.far)
    return jnp.maximum(jnp.sum(jnp.where(ok, (2.0 * allow + 1.0) ** 2, 0.0)), 1.0)


def coverage_value(model: Search3DPOMDP, marginals: jax.Array, state: ObjectState,
                   viewed: jax.Array, gamma: float | None = None,
                   rate: jax.Array | float | None = None, tau: jax.Array | None = None,
                   known: jax.Array | None = None) -> jax.Array:
    """float32: the coverage heuristic of a search leaf (see :func:`coverage_pouct`).

    Args:
      model: the agent's :class:`Search3DPOMDP`.
      marginals: float32[k, C], each target's root-belief mass on "unfound at voxel v"
        (``ObjectHistograms.probs[:, :C]``); need not be normalised.
      state: the leaf's :class:`~pomdpjax.models.objects.ObjectState` (robot pose,
        targets' voxels and found flags).
      viewed: bool[C], the voxels viewed on the path from the root.
      gamma: the discount (``None``: the model's).
      rate: steps per voxel of the coverage schedule; ``None``:
        ``1.5 / voxels_per_look(model)``.
      tau: int32[C], :func:`look_moves` of the robot's position (computed when ``None``).
      known: bool[k], targets whose voxel the search knows (``None``: those whose
        voxel is in ``viewed``).
    """
    c, k = model.num_voxels, model.n_targets
    chex.assert_shape(marginals, (k, c))
    chex.assert_shape(viewed, (c,))
    chex.assert_shape(state.objects.voxel, (k,))
    g = float(model.discount if gamma is None else gamma)
    lam = 1.5 / voxels_per_look(model) if rate is None else jnp.asarray(rate, jnp.float32)
    big = model.n ** 3
    tau = look_moves(model, state.robot.pos) if tau is None else jnp.asarray(tau, jnp.int32)
    cand = ~model.obstacle_mask & ~viewed & (tau < big)
    w = jnp.where(cand[None, :], jnp.maximum(marginals, 0.0), 0.0)      # [k, C]
    total = jnp.sum(w, axis=1, keepdims=True)
    w = w / jnp.maximum(total, 1e-30)
    mass = jnp.sum(w, axis=0)
    order = jnp.argsort(jnp.where(cand, tau.astype(jnp.float32) * 4.0 - mass, jnp.inf))
    rank = jnp.zeros((c,), jnp.float32).at[order].set(jnp.arange(c, dtype=jnp.float32))
    when = tau.astype(jnp.float32) + rank * lam                          # [C] detect step
    disc = jnp.power(g, when)
    searched = model.find_reward * jnp.sum(w * disc[None, :], axis=1)   # [k]
    vox = jnp.asarray(state.objects.voxel, jnp.int32)
    known = viewed[vox] if known is None else jnp.asarray(known, bool)   # voxel known
    known_when = tau[vox].astype(jnp.float32)
    known_v = jnp.where(tau[vox] < big, model.find_reward * jnp.power(g, known_when), 0.0)
    per = jnp.where(known, known_v, jnp.where(total[:, 0] > 0, searched, 0.0))
    per = jnp.where(state.objects.found, 0.0, per)
    return jnp.sum(per).astype(jnp.float32)


def known_targets(model: Search3DPOMDP, marginals: jax.Array, state: TrackedState,
                  threshold: float = 0.5) -> jax.Array:
    """bool[k]: targets whose voxel every history through the search node knows: seen
    on the path (in ``viewed``), or holding more than ``threshold`` of the root
    belief's unfound mass (``marginals`` float32[k, C])."""
    vox = jnp.asarray(state.state.objects.voxel, jnp.int32)
    m = jnp.maximum(marginals, 0.0)
    share = jnp.take_along_axis(m, vox[:, None], axis=1)[:, 0] / jnp.maximum(m.sum(1), 1e-30)
    return state.viewed[vox] | (share > threshold)


def detect_prior(model: Search3DPOMDP, marginals: jax.Array, visits: int = 10):
    """An action prior on :class:`TrackedState`: DETECT starts with ``visits``
    visits at ``-find_reward`` unless an unfound target of :func:`known_targets` is
    in view now (then, like the other actions, it starts empty): the search does
    not spend simulations on a DETECT that the node's history cannot justify. ``visits = 0``: no
    prior (every action starts empty)."""
    a = NUM_ACTIONS

    def prior(s):
        if visits <= 0:
            return jnp.zeros((a,), jnp.int32), jnp.zeros((a,), jnp.float32)
        objs = s.state.objects
        vox = jnp.asarray(objs.voxel, jnp.int32)
        sure = known_targets(model, marginals, s) & ~objs.found & model.in_view(s.state.robot, vox)
        sure = jnp.any(sure)
        counts = jnp.zeros((a,), jnp.int32).at[a - 1].set(jnp.where(sure, 0, int(visits)))
        values = jnp.zeros((a,), jnp.float32).at[a - 1].set(
            jnp.where(sure, 0.0, -model.find_reward))
        return counts, values

    return prior


def node_probs(model: Search3DPOMDP, marginals: jax.Array, state: TrackedState,
               known: jax.Array) -> jax.Array:
    """float32[k, 2C]: the belief a search node stands for, in ``ObjectHistograms``
    layout (index ``found * C + voxel``): a found or known target at its voxel, else
    the root marginals off the path's viewed voxels, renormalised (the root marginals
    when nothing is left)."""
    c = model.num_voxels
    objs = state.state.objects
    vox = jnp.asarray(objs.voxel, jnp.int32)
    m = jnp.maximum(marginals, 0.0)
    off = jnp.where(state.viewed[None, :], 0.0, m)
    off = jnp.where(off.sum(1, keepdims=True) > 0, off, m)
    off = off / jnp.maximum(off.sum(1, keepdims=True), 1e-30)
    at = jax.nn.one_hot(vox, c, dtype=jnp.float32)
    unfound = jnp.where(known[:, None], at, off)
    found = objs.found[:, None]
    return jnp.concatenate([jnp.where(found, 0.0, unfound), jnp.where(found, at, 0.0)], axis=1)


def greedy_prior(model: Search3DPOMDP, marginals: jax.Array, visits: int = 10,
                 preferred_visits: int = 20, leaf: Any = None, tables: Any = None):
    """:func:`detect_prior`, and the greedy-coverage action
    (:func:`~pomdpjax.envs.search3d.baselines.greedy_action` on :func:`node_probs`)
    preferred: it starts with ``preferred_visits`` visits at the node's leaf value
    (``leaf(state)``, float32), pomdp-py's preferred-action prior. ``tables``:
    :func:`~pomdpjax.envs.search3d.baselines.greedy_tables` of ``model`` at reach
    ``max(1, n - 1)`` (the same action at ``O(C)`` a node)."""

    base = detect_prior(model, marginals, visits)
    c, reach = model.num_voxels, max(1, model.n - 1)

    def prior(s):
        counts, values = base(s)
        if preferred_visits <= 0:
            return counts, values
        known = known_targets(model, marginals, s)
        probs = node_probs(model, marginals, s, known)
        a, _ = greedy_action(model, probs, s.state.robot,
                             (jnp.int32(-1), jnp.zeros((c,), bool)), reach, tables=tables)
        counts = counts.at[a].set(int(preferred_visits))
        values = values.at[a].set(leaf(s))
        return counts, values

    return prior


def coverage_pouct(num_sims: int = 400, max_depth: int = 10, exploration_const: float = 1000.0,
                   discount: float | None = None, *, reuse_tree: bool = True,
                   rate: float | None = None, prior_visits: int = 10,
                   preferred_visits: int = 200, no_reversal: bool = True,
                   **settings: Any) -> Planner:
    """PO-UCT on :class:`ViewTracking` with :func:`coverage_value` leaves, named
    ``"pouct-coverage"``; the belief must be an
    :class:`~pomdpjax.beliefs.objects.ObjectHistograms` (its marginals feed the
    leaf). ``settings``: other :class:`~pomdpjax.solvers.tree.TreeSearchConfig`
    fields (not ``rollout_policy``).

    ``no_reversal``: the move that undoes the last step's move is not taken while
    another visited legal root action exists (the next best by Q is). A move
    changes no belief, so without it the search can return to the same pose and
    belief and repeat its choice forever (two opposite moves in turn). The
    planner state is then ``(PO-UCT's state, int32 the banned move or -1)``.

    Raises:
      ValueError: a bad setting (naming it).  TypeError: a model that is not a
      :class:`Search3DPOMDP` or a belief that is not an ``ObjectHistograms``.
    """
    from pomdpjax.beliefs.objects import ObjectHistograms
    from pomdpjax.solvers.pouct import pouct_from_config
    from pomdpjax.solvers.tree import check_tree_model

    if "rollout_policy" in settings:
        raise ValueError("coverage_pouct: rollout_policy is not used (the leaf is the heuristic)")
    if rate is not None and not float(rate) > 0.0:
        raise ValueError(f"coverage_pouct: rate must be > 0, got {rate!r}")
    cfg = TreeSearchConfig(num_sims=num_sims, max_depth=max_depth, discount=discount,
                           exploration_const=float(exploration_const), reuse_tree=reuse_tree,
                           **settings)

    def check(model, belief):
        if not isinstance(model, Search3DPOMDP):
            raise TypeError(f"coverage_pouct: model must be a Search3DPOMDP, got {type(model).__name__}")
        if not isinstance(belief, ObjectHistograms):
            raise TypeError(f"coverage_pouct: belief must be an ObjectHistograms, "
                            f"got {type(belief).__name__}")
        check_tree_model(model, "coverage_pouct")

    def prepare(model):
        """The view, move and greedy tables (up to TABLE_VOXELS voxels), once an episode."""
        if not isinstance(model, Search3DPOMDP):
            raise TypeError(f"coverage_pouct: model must be a Search3DPOMDP, got {type(model).__name__}")
        if model.num_voxels > TABLE_VOXELS:
            return None
        greedy = greedy_tables(model, max(1, model.n - 1))
        return look_moves_table(model, greedy.views), greedy

    def parts(model, belief, aux):
        c = model.num_voxels
        tables = aux is not None
        taus, greedy = aux if tables else (None, None)
        wm = ViewTracking(model, greedy.views if tables else None)
        marg = belief.probs[:, :c]

        def value(s):
            tau = taus[camera.voxel_index(s.state.robot.pos, model.n)] if tables else None
            return coverage_value(model, marg, s.state, s.viewed, cfg.gamma(model), rate, tau,
                                  known_targets(model, marg, s))

        def leaf(key, m, s, steps_left, gamma):
            del key, m, steps_left, gamma
            return value(s)

        run_cfg = dataclasses.replace(cfg, action_prior=greedy_prior(
            model, marg, prior_visits, preferred_visits, value, greedy))

        return wm, (lambda k: wm.wrap(belief.sample(k))), leaf, run_cfg

    def search(model, belief, aux):
        check(model, belief)
        return parts(model, belief, aux)

    base = pouct_from_config(cfg, "pouct-coverage", search=search, prepare=prepare)
    return _without_reversals(base) if no_reversal else base


def _without_reversals(base: Planner) -> Planner:
    """``base`` (a tree planner) whose root action is never the reverse of the last
    move (see :func:`coverage_pouct`'s ``no_reversal``)."""
    def init(key, model, belief):
        return base.init(key, model, belief), jnp.int32(-1)

    def plan(key, model, belief, state):
        inner, banned = state
        a, inner, info = base.plan(key, model, belief, inner)
        tree = info["tree"]
        q, n, legal = tree.q_values[0], tree.action_visits[0], tree.legal[0]
        ok = legal & (n > 0) & (jnp.arange(q.shape[0]) != banned)
        alt = jnp.argmax(jnp.where(ok, q, -jnp.inf)).astype(jnp.int32)
        return jnp.where((a == banned) & ok.any(), alt, a), (inner, banned), info

    def update(key, model, belief, state, action, observation):
        inner, _ = state
        belief, inner = base.update(key, model, belief, inner, action, observation)
        a = jnp.asarray(action, jnp.int32)
        move = a < len(MOVES)                       # moves come in pairs +d, -d: a ^ 1 undoes a
        return belief, (inner, jnp.where(move, a ^ 1, -1).astype(jnp.int32))

    return Planner(init, plan, update, base.name)
