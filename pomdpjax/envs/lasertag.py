"""Laser Tag (Somani, Ye, Hsu & Lee, DESPOT, NIPS 2013), as LaserTag.jl emulates it.

Source followed: LaserTag.jl (JuliaPOMDP; ``src/LaserTag.jl``, ``actions.jl``,
``transition.jl``, ``obs_models.jl``: the ``DESPOTEmu`` observation model, which
reproduces the DESPOT C++ ``lasertag`` readings; ``problem_gen.jl``:
``gen_lasertag``), the Laser Tag of the POMCPOW paper (Sunberg & Kochenderfer,
ICAPS 2018) with ``robot_position_known = false``.

* Floor: ``n_rows = 7`` by ``n_cols = 11`` cells with ``8`` obstacles. Cells are
  ``(col, row)``, 0-based, ``row + 1`` is north. The default layout is
  LaserTag.jl's ``cpp_emu_lasertag(4)`` (:data:`DESPOT_OBSTACLES`);
  ``make_lasertag(seed=s)`` draws ``n_obstacles`` distinct cells instead, as
  ``gen_lasertag`` does.
* State (:class:`LaserTagState`): robot and opponent cells (``int32[2]`` each) and
  ``terminal`` (the opponent was tagged).
* Actions (``int32``): ``0 N, 1 E, 2 S, 3 W, 4 TAG`` (LaserTag.jl's order without
  diagonal moves, ``TAG_ACTION = 5`` there). A move into a wall or an obstacle
  leaves the mover in place.
* Opponent (``base_tag.cpp`` as LaserTag.jl ports it), from the cells before the
  robot's move: w.p. 0.4 it steps along x away from the robot (0.2 each way when
  they share a column), w.p. 0.4 along y likewise, else it stays; a blocked step
  is a stay.
* Reward: a move costs ``step_cost = 1``; TAG on the opponent's cell pays
  ``tag_reward = 10`` and ends the episode, elsewhere it costs ``tag_reward``.
* Initial state: robot and opponent independently uniform over all the floor's
  cells (LaserTag.jl's ``LTInitialBelief``; obstacle cells included, where the
  DESPOT C++ program draws free cells only).
* Observation ``int32[8]``: when robot and opponent share a cell, ``-1`` on every
  beam (``D_SAME_LOC``); otherwise one reading per direction ``N, E, S, W, NE, SE,
  SW, NW``. With ``c`` the number of clear cells before the first wall, obstacle or
  the opponent, and ``d = c + 1`` (cardinal) or ``d = (c + 1) √2`` (diagonal), the
  reading is ``max(0, floor(d - |n|))``, ``n ~ N(0, reading_std²)``,
  ``reading_std = 2.5``. Its pmf (:meth:`LaserTag.reading_log_probs`) is
  ``P(0) = P(|n| > d - 1)`` and ``P(r) = P(max(d - r - 1, 0) < |n| <= d - r)`` for
  ``1 <= r < d``.
* γ = 0.95.

``obs_key`` packs the eight readings into one int32, ``sum_i (o_i + 1) B^i`` with
``B`` one more than the largest possible reading plus one
(:attr:`LaserTag.key_base`, 12 on the default floor): exact (one key per
observation) while ``B^8 < 2^31``, a wrapping hash beyond.

Departures: LaserTag.jl draws a new map for every episode; a model here holds one
map (``obstacles`` is an array leaf, so a batch of maps is a ``vmap`` over models).
"""
from __future__ import annotations

import functools
import math
from typing import Any, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from pomdpjax import sampling
from pomdpjax.envs._mdp_tables import table_leaf, table_policy
from pomdpjax.models.protocol import POMDP, check_action, is_concrete
from pomdpjax.pytree import pytree_dataclass, static_field

__all__ = ["LaserTag", "LaserTagState", "make_lasertag", "DESPOT_OBSTACLES", "BEAM_DIRS",
           "mdp_q_values", "mdp_values", "mdp_leaf", "mdp_policy",
           "NORTH", "EAST", "SOUTH", "WEST", "TAG", "SAME_LOC"]

NORTH, EAST, SOUTH, WEST, TAG = 0, 1, 2, 3, 4
ACTIONS = ("north", "east", "south", "west", "tag")
#: int32[5, 2]: the robot's step ``(dcol, drow)`` of each action (TAG: none).
ACTION_DIRS = np.array([[0, 1], [1, 0], [0, -1], [-1, 0], [0, 0]], np.int32)
#: int32[8, 2]: the laser directions N, E, S, W, NE, SE, SW, NW.
BEAM_DIRS = np.array([[0, 1], [1, 0], [0, -1], [-1, 0],
                      [1, 1], [1, -1], [-1, -1], [-1, 1]], np.int32)
#: The reading on every beam when robot and opponent share a cell.
SAME_LOC = -1
#: ``(col, row)`` of LaserTag.jl's ``cpp_emu_lasertag(4)`` obstacles, 0-based.
DESPOT_OBSTACLES = ((4, 6), (1, 5), (3, 2), (2, 1), (3, 1), (7, 1), (9, 1), (3, 0))
_SQRT2 = math.sqrt(2.0)


@pytree_dataclass
class LaserTagState:
    """A Laser Tag state.

    Attributes:
      robot: int32[2], the robot's ``(col, row)``.
      opponent: int32[2], the opponent's ``(col, row)``.
      terminal: bool, the opponent was tagged.
    """

    robot: jax.Array
    opponent: jax.Array
    terminal: jax.Array


@pytree_dataclass
class LaserTag(POMDP):
    """Laser Tag (see the module docstring).

    Attributes: obstacles (bool[n_rows, n_cols], indexed ``[row, col]``),
    reading_std (float32, 2.5), tag_reward (10), step_cost (1). Static: discount
    (0.95).
    """

    obstacles: jax.Array
    reading_std: jax.Array
    tag_reward: jax.Array
    step_cost: jax.Array
    discount: float = static_field(default=0.95)

    num_actions = 5

    @property
    def shape(self) -> tuple[int, int]:
        """``(n_rows, n_cols)``."""
        return tuple(self.obstacles.shape[-2:])

    @property
    def key_base(self) -> int:
        """``B = r_max + 2``, ``r_max = max(max(n_rows, n_cols) - 1, floor(√2 min(n_rows,
        n_cols)))`` the largest reading, so ``o_i + 1`` is a digit in ``[0, B)``."""
        rows, cols = self.shape
        return max(max(rows, cols) - 1, int(math.floor(_SQRT2 * min(rows, cols)))) + 2

    def _blocked(self, cell: jax.Array) -> jax.Array:
        """bool: ``cell`` (int32[..., 2]) is outside the floor or an obstacle."""
        rows, cols = self.shape
        c, r = cell[..., 0], cell[..., 1]
        outside = (c < 0) | (c >= cols) | (r < 0) | (r >= rows)
        return outside | self.obstacles[jnp.clip(r, 0, rows - 1), jnp.clip(c, 0, cols - 1)]

    def _step_if_clear(self, cell: jax.Array, delta: jax.Array) -> jax.Array:
        nxt = cell + delta
        return jnp.where(self._blocked(nxt), cell, nxt).astype(jnp.int32)

    def opponent_moves(self, robot: jax.Array, opponent: jax.Array) -> tuple[jax.Array, jax.Array]:
        """(dest int32[5, 2], prob float32[5]) over (+y, -y, +x, -x, stay); a blocked
        step's mass goes to the stay."""
        steps = jnp.asarray([[0, 1], [0, -1], [1, 0], [-1, 0]], jnp.int32)
        dx, dy = opponent[0] - robot[0], opponent[1] - robot[1]

        def share(delta, positive):
            return jnp.where(delta == 0, 0.2, jnp.where((delta > 0) == positive, 0.4, 0.0))

        p = jnp.stack([share(dy, True), share(dy, False), share(dx, True), share(dx, False)])
        dest = jax.vmap(lambda d: opponent + d)(steps)
        p = jnp.where(self._blocked(dest), 0.0, p).astype(jnp.float32)
        dest = jnp.concatenate([dest, opponent[None]]).astype(jnp.int32)
        return dest, jnp.concatenate([p, (1.0 - jnp.sum(p))[None]])

    def clear_cells(self, state: LaserTagState) -> jax.Array:
        """int32[8]: clear cells from the robot along each beam before the first
        wall, obstacle or the opponent."""
        rows, cols = self.shape
        k = jnp.arange(1, max(rows, cols) + 1, dtype=jnp.int32)
        cells = state.robot[None, None, :] + k[None, :, None] * jnp.asarray(BEAM_DIRS)[:, None, :]
        opaque = self._blocked(cells) | jnp.all(cells == state.opponent[None, None, :], axis=-1)
        return jnp.argmax(opaque, axis=1).astype(jnp.int32)

    def beam_lengths(self, state: LaserTagState) -> jax.Array:
        """float32[8]: ``d`` of each beam, ``c + 1`` (cardinal) or ``(c + 1) √2``."""
        scale = jnp.asarray([1.0] * 4 + [_SQRT2] * 4, jnp.float32)
        return (self.clear_cells(state) + 1).astype(jnp.float32) * scale

    def reading_log_probs(self, d: jax.Array, readings: jax.Array) -> jax.Array:
        """log P(reading) of a beam of length ``d`` (float32), elementwise over
        int32 ``readings`` (``-inf`` off the support ``0 .. ceil(d) - 1``)."""
        r = jnp.asarray(readings, jnp.float32)
        scale = self.reading_std * _SQRT2
        hi = d - r
        lo = jnp.maximum(d - r - 1.0, 0.0)
        p_pos = jax.scipy.special.erfc(lo / scale) - jax.scipy.special.erfc(hi / scale)
        p_zero = jax.scipy.special.erfc((d - 1.0) / scale)
        p = jnp.where(r == 0, p_zero, jnp.where((r >= 1) & (hi > 0), p_pos, 0.0))
        return jnp.log(jnp.maximum(p, 0.0)).astype(jnp.float32)

    def paper_leaf(self, solver: str) -> dict:
        """The POMCPOW paper's leaf estimator of ``solver`` on this model, as widening
        settings: ``pomcpow``: ``{"leaf_value": mdp_leaf(self)}``; ``pft``:
        ``{"rollout_policy": mdp_policy(self)}`` (value iteration on the host); ``{}``
        for another solver or a traced model."""
        if solver not in ("pomcpow", "pft") or not is_concrete(self.obstacles):
            return {}
        q = mdp_q_values(self)
        return ({"leaf_value": mdp_leaf(self, q)} if solver == "pomcpow"
                else {"rollout_policy": mdp_policy(self, q)})

    # ----- generative interface ------------------------------------------------------
    def init_state(self, key: jax.Array) -> LaserTagState:
        """Robot and opponent independently uniform over all the floor's cells
        (LaserTag.jl's ``LTInitialBelief``, obstacle cells included)."""
        rows, cols = self.shape
        i = jax.random.randint(key, (2,), 0, rows * cols, dtype=jnp.int32)
        cells = jnp.stack([i % cols, i // cols], axis=-1).astype(jnp.int32)
        return LaserTagState(cells[0], cells[1], jnp.asarray(False))

    def successors(self, state: LaserTagState,
                   action: jax.Array) -> tuple[LaserTagState, jax.Array]:
        """Every successor of ``(state, action)`` with its probability: (a
        :class:`LaserTagState` of int32[5, 2] cells and bool[5] ``terminal``,
        float32[5]), one per opponent move of :meth:`opponent_moves`. A tag on the
        opponent's cell (and a terminal state) gives five equal successors whose
        probabilities sum to 1. :meth:`transition` draws from these."""
        a = jnp.asarray(action, jnp.int32)
        robot, opp = state.robot, state.opponent
        caught = (a == TAG) & jnp.all(robot == opp)
        dest, prob = self.opponent_moves(robot, opp)
        robot2 = self._step_if_clear(robot, jnp.asarray(ACTION_DIRS)[a])
        r5 = jnp.broadcast_to(jnp.where(caught, robot, robot2), (5, 2))
        o5 = jnp.where(caught, opp[None, :], dest)
        nxt = LaserTagState(r5.astype(jnp.int32), o5.astype(jnp.int32),
                            jnp.broadcast_to(caught, (5,)))
        same = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (5,) + jnp.shape(x)), state)
        succ = jax.tree_util.tree_map(lambda old, new: jnp.where(state.terminal, old, new),
                                      same, nxt)
        return succ, prob

    def transition(self, key: jax.Array, state: LaserTagState, action: jax.Array) -> LaserTagState:
        check_action(action, self.num_actions)
        succ, prob = self.successors(state, action)
        u = jax.random.uniform(key)
        cdf = sampling.prefix_sum(prob)
        pick = jnp.minimum(jnp.sum(u >= cdf[:-1]), 4)
        return jax.tree_util.tree_map(lambda x: x[pick], succ)

    def observe(self, key: jax.Array, next_state: LaserTagState, action: jax.Array) -> jax.Array:
        noise = jnp.abs(self.reading_std * jax.random.normal(key, (8,), jnp.float32))
        reading = jnp.maximum(0.0, jnp.floor(self.beam_lengths(next_state) - noise))
        reading = reading.astype(jnp.int32)
        same = jnp.all(next_state.robot == next_state.opponent)
        return jnp.where(same, SAME_LOC, reading).astype(jnp.int32)

    def reward(self, state: LaserTagState, action: jax.Array,
            next_state: LaserTagState) -> jax.Array:
        """``-step_cost`` per move; TAG: ``+tag_reward`` on the opponent's cell,
        else ``-tag_reward``; 0 from the terminal state."""
        del next_state
        check_action(action, self.num_actions)
        a = jnp.asarray(action, jnp.int32)
        same = jnp.all(state.robot == state.opponent)
        r = jnp.where(a == TAG, jnp.where(same, self.tag_reward, -self.tag_reward), -self.step_cost)
        return jnp.where(state.terminal, 0.0, r).astype(jnp.float32)

    def is_terminal(self, state: LaserTagState) -> jax.Array:
        return jnp.asarray(state.terminal, bool)

    def step(self, key, state, action):
        check_action(action, self.num_actions)
        return super().step(key, state, action)

    def obs_key(self, observation: jax.Array) -> jax.Array:
        """int32: ``sum_i (o_i + 1) B^i`` with ``B`` = :attr:`key_base` (wrapping
        int32 arithmetic; exact while ``B^8 < 2^31``)."""
        base = self.key_base
        w = jnp.asarray([base ** i % 2 ** 32 for i in range(8)], jnp.uint32)
        o = jnp.asarray(observation, jnp.int32) + 1
        h = jnp.sum(jax.lax.bitcast_convert_type(o, jnp.uint32) * w, dtype=jnp.uint32)
        return jax.lax.bitcast_convert_type(h, jnp.int32)

    # ----- explicit interface ------------------------------------------------------------
    def obs_log_prob(self, observation: jax.Array, next_state: LaserTagState,
            action: jax.Array) -> jax.Array:
        """Sum of the beams' :meth:`reading_log_probs`; the all ``-1`` observation
        has probability 1 on a shared cell and 0 elsewhere."""
        o = jnp.asarray(observation, jnp.int32)
        same = jnp.all(next_state.robot == next_state.opponent)
        lp = jnp.sum(self.reading_log_probs(self.beam_lengths(next_state), o))
        lp_same = jnp.where(jnp.all(o == SAME_LOC), 0.0, -jnp.inf)
        return jnp.where(same, lp_same, lp).astype(jnp.float32)

    def init_log_prob(self, state: LaserTagState) -> jax.Array:
        rows, cols = self.shape

        def on_floor(c):
            return (c[0] >= 0) & (c[0] < cols) & (c[1] >= 0) & (c[1] < rows)

        ok = on_floor(state.robot) & on_floor(state.opponent) & ~state.terminal
        return jnp.where(ok, -2.0 * math.log(rows * cols), -jnp.inf).astype(jnp.float32)

def _obstacle_grid(obstacles: Any, seed: Any, n_rows: int, n_cols: int,
                   n_obstacles: int) -> np.ndarray:
    grid = np.zeros((n_rows, n_cols), bool)
    if obstacles is not None and seed is not None:
        raise ValueError("give obstacles or seed, not both")
    if seed is not None:
        if n_obstacles >= n_rows * n_cols:
            raise ValueError(f"n_obstacles must be < n_rows * n_cols = {n_rows * n_cols}, "
                             f"got {n_obstacles}")
        cells = np.random.default_rng(seed).permutation(n_rows * n_cols)[:n_obstacles]
        grid.reshape(-1)[cells] = True
        return grid
    cells = DESPOT_OBSTACLES if obstacles is None else obstacles
    for cell in cells:
        c, r = (int(v) for v in cell)
        if not (0 <= c < n_cols and 0 <= r < n_rows):
            raise ValueError(f"obstacles: cell {tuple(cell)} is outside the "
                             f"{n_cols} x {n_rows} floor (expected (col, row), 0-based)")
        grid[r, c] = True
    if grid.all():
        raise ValueError("obstacles: at least one cell must be free")
    return grid


def make_lasertag(obstacles: Sequence[Sequence[int]] | None = None, seed: int | None = None,
                  n_rows: int = 7, n_cols: int = 11, n_obstacles: int = 8,
                  reading_std: float = 2.5, tag_reward: float = 10.0, step_cost: float = 1.0,
                  discount: float = 0.95) -> LaserTag:
    """Build Laser Tag.

    Args:
      obstacles: ``(col, row)`` cells, 0-based; default :data:`DESPOT_OBSTACLES`
        (its cells must fit the floor).
      seed: instead of ``obstacles``, draw ``n_obstacles`` distinct cells with
        ``numpy.random.default_rng(seed)``.
      n_rows, n_cols: floor size (7 x 11).
      reading_std: the laser noise (2.5). tag_reward, step_cost, discount: as named.

    Raises:
      ValueError: naming the argument (sizes not positive ints, a cell off the
        floor, ``reading_std <= 0``, ``discount`` outside (0, 1], both
        ``obstacles`` and ``seed``).
    """
    for name, v in (("n_rows", n_rows), ("n_cols", n_cols)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v <= 0:
            raise ValueError(f"{name} must be a positive int, got {v!r}")
    if isinstance(n_obstacles, bool) or not isinstance(n_obstacles, (int, np.integer)) \
            or n_obstacles < 0:
        raise ValueError(f"n_obstacles must be an int >= 0, got {n_obstacles!r}")
    if is_concrete(reading_std) and not np.all(np.asarray(reading_std, np.float64) > 0):
        raise ValueError(f"reading_std must be > 0, got {reading_std}")
    if not 0.0 < float(discount) <= 1.0:
        raise ValueError(f"discount must be in (0, 1], got {discount}")
    grid = _obstacle_grid(obstacles, seed, int(n_rows), int(n_cols), int(n_obstacles))
    f = lambda v: jnp.asarray(v, jnp.float32)  # noqa: E731
    return LaserTag(jnp.asarray(grid), f(reading_std), f(tag_reward), f(step_cost),
                    discount=float(discount))



# ----- the fully observable MDP (leaf values and rollout policies) ----------------------
def _cell_index(model: LaserTag, cell: jax.Array) -> jax.Array:
    """int32: ``row * n_cols + col`` of ``cell`` (int32[..., 2]), clipped to the floor."""
    rows, cols = model.shape
    return (jnp.clip(cell[..., 1], 0, rows - 1) * cols
            + jnp.clip(cell[..., 0], 0, cols - 1)).astype(jnp.int32)


def mdp_q_values(model: LaserTag, tol: float = 1e-6, max_iters: int = 5000) -> jax.Array:
    """The fully observable MDP's optimal Q of every state and action, by value
    iteration (float64 on the host) over all ``C² `` robot / opponent cell pairs,
    ``C = n_rows n_cols``, from the model's own :meth:`LaserTag.successors` and
    :meth:`LaserTag.reward` (the terminal state's value is 0).

    Returns:
      float32[C, C, 5]: ``Q[robot_cell, opponent_cell, action]``, cells indexed
      ``row * n_cols + col``.

    Raises:
      ValueError: ``tol`` not > 0 or ``max_iters`` not a positive int.
      RuntimeError: the sweeps did not reach ``tol`` within ``max_iters``.
    """
    if not float(tol) > 0:
        raise ValueError(f"tol must be > 0, got {tol}")
    if isinstance(max_iters, bool) or not isinstance(max_iters, int) or max_iters <= 0:
        raise ValueError(f"max_iters must be a positive int, got {max_iters!r}")
    rows, cols = model.shape
    c = rows * cols
    idx = np.arange(c)
    cells = np.stack([idx % cols, idx // cols], -1).astype(np.int32)
    states = LaserTagState(jnp.asarray(np.repeat(cells, c, 0)), jnp.asarray(np.tile(cells, (c, 1))),
                           jnp.zeros((c * c,), bool))
    acts = jnp.arange(model.num_actions, dtype=jnp.int32)

    @jax.jit
    def tables(m, s):
        def one(st, a):
            succ, prob = m.successors(st, a)
            nxt = jnp.where(succ.terminal, c * c,
                            _cell_index(m, succ.robot) * c + _cell_index(m, succ.opponent))
            return nxt, prob, m.reward(st, a, st)
        return jax.vmap(jax.vmap(one, (None, 0)), (0, None))(s, acts)

    nxt, prob, rew = (np.asarray(x) for x in tables(model, states))   # [S, A, 5], [S, A]
    prob, rew = prob.astype(np.float64), rew.astype(np.float64)
    gamma = float(model.discount)
    v = np.zeros(c * c + 1)
    for _ in range(max_iters):
        q = rew + gamma * np.sum(prob * v[nxt], axis=-1)
        v_new = np.append(q.max(-1), 0.0)
        delta = np.max(np.abs(v_new - v))
        v = v_new
        if delta < tol:
            return jnp.asarray(q.reshape(c, c, -1), jnp.float32)
    raise RuntimeError(f"Laser Tag value iteration did not reach tol={tol} in "
                       f"max_iters={max_iters} sweeps (last change {delta:.3g})")


def mdp_values(model: LaserTag, q: jax.Array | None = None) -> jax.Array:
    """float32[C, C]: the fully observable MDP's optimal value ``V[robot_cell,
    opponent_cell]`` (``max_a`` of :func:`mdp_q_values`, or of ``q`` when given)."""
    q = mdp_q_values(model) if q is None else jnp.asarray(q, jnp.float32)
    return jnp.max(q, axis=-1)


def _lookup(model: LaserTag, table: jax.Array, state: LaserTagState) -> jax.Array:
    return table[_cell_index(model, state.robot), _cell_index(model, state.opponent)]


def mdp_leaf(model: LaserTag, q: jax.Array | None = None):
    """``(state, steps_left) -> float32``: the MDP value of ``state`` (0 when
    terminal; ``steps_left`` is ignored, as POMCPOW.jl's ``FOValue``), for the
    widening solvers' ``leaf_value`` setting."""
    return table_leaf(mdp_values(model, q), functools.partial(_lookup, model),
                      lambda state: state.terminal)


def mdp_policy(model: LaserTag, q: jax.Array | None = None):
    """``(key, state) -> int32 action``: greedy on the MDP's Q (the QMDP policy on a
    known state; ties to the lowest action; ``key`` unused), for ``rollout_policy``."""
    q = mdp_q_values(model) if q is None else jnp.asarray(q, jnp.float32)
    return table_policy(q, functools.partial(_lookup, model))
