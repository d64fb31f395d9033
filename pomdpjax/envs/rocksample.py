"""RockSample(n, k) (Smith & Simmons 2004).

A rover on an ``n x n`` grid knows its own position and the positions of ``k``
rocks, but not which rocks are good. Coordinates are ``(x, y)`` with ``x`` the
column and ``y`` the row; **north is y - 1**, south y + 1, east x + 1, west x - 1
(the convention of ``../shared/data/pomdp/REFERENCE.md``).

Actions (``int32``)::

    0 NORTH   1 SOUTH   2 EAST   3 WEST   4 SAMPLE   5 + i  CHECK_i  (i < k)

Rules (REFERENCE.md):

* moving east off the grid pays ``+10`` and enters the terminal state;
* any other move off the grid costs ``-100`` and the rover stays where it is;
* sampling a good rock pays ``+10``, a bad rock ``-10``; the rock is bad afterwards;
* sampling where there is no rock costs ``-100`` (the rover stays);
* ``CHECK_i`` reports rock ``i`` correctly with probability
  ``(1 + 2^(-d / 20)) / 2``, ``d`` the Euclidean distance from the rover to rock
  ``i`` (the 20 is the half-efficiency distance ``half_efficiency``);
* no step cost; the initial state has the rover at the start cell and each rock
  good with probability 1/2, independently; γ = 0.95.

Observations (``int32``): ``0`` none (moves and sampling), ``1`` good, ``2`` bad.

The state is :class:`RockSampleState` ``(position int32[2], rocks bool[k],
terminal bool)``. All terminal states are one state: ``transition_log_prob`` and
the enumeration treat any state with ``terminal=True`` as the same absorbing state
(its position and rocks are left as they were when the rover exited, which keeps
the generative step cheap, and carry no meaning).

The standard layouts of RockSample(7, 8) and (11, 11) are built in; other sizes
get a random layout drawn from ``seed`` (start at ``(0, n // 2)``, rocks on
distinct cells other than the start).
"""
from __future__ import annotations

from typing import Any, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from pomdpjax.beliefs.base import Belief
from pomdpjax.models.base import POMDP, check_action
from pomdpjax.pytree import pytree_dataclass, replace, static_field
from pomdpjax.policies import legal_uniform_action

__all__ = [
    "RockSample", "RockSampleState", "make_rocksample", "STANDARD_LAYOUTS", "random_layout",
    "NORTH", "SOUTH", "EAST", "WEST", "SAMPLE", "CHECK_0",
    "OBS_NONE", "OBS_GOOD", "OBS_BAD", "MAX_TABULAR_STATES", "RockSampleKnowledge", "KnowledgeState", "with_knowledge",
    "preferred_actions", "smart_rollout", "knowledge", "RockBelief",
]

NORTH, SOUTH, EAST, WEST, SAMPLE, CHECK_0 = 0, 1, 2, 3, 4, 5
OBS_NONE, OBS_GOOD, OBS_BAD = 0, 1, 2
OBSERVATIONS = ("none", "good", "bad")
#: (dx, dy) of NORTH, SOUTH, EAST, WEST (north = y - 1).
_MOVES = np.array([[0, -1], [0, 1], [1, 0], [-1, 0]], dtype=np.int32)
#: ``as_tabular`` refuses larger instances (the dense T alone is A * S * S floats).
MAX_TABULAR_STATES = 2048
_LOG_HALF = float(np.log(0.5))

#: ``(n, k) -> (start (x, y), rock positions ((x, y), ...))`` from REFERENCE.md.
STANDARD_LAYOUTS: dict[tuple[int, int], tuple[tuple[int, int], tuple[tuple[int, int], ...]]] = {
    (7, 8): ((0, 3), ((2, 0), (0, 1), (3, 1), (6, 3), (2, 4), (3, 4), (5, 5), (1, 6))),
    (11, 11): ((0, 5), ((0, 3), (0, 7), (1, 8), (2, 4), (3, 3), (3, 8), (4, 3), (5, 8),
                        (6, 1), (9, 3), (9, 9))),
}


@pytree_dataclass
class RockSampleState:
    """A RockSample state.

    Attributes:
      position: int32[2], ``(x, y)`` of the rover.
      rocks: bool[k], ``True`` where rock ``i`` is good.
      terminal: bool scalar, the rover has left the grid to the east.
    """

    position: jax.Array
    rocks: jax.Array
    terminal: jax.Array


@pytree_dataclass
class RockSample(POMDP):
    """RockSample(n, k) as pure functions (see the module docstring for the rules).

    Attributes (leaves, so ``vmap`` over a batch of models works):
      rock_positions: int32[k, 2], ``(x, y)`` of each rock.
      start: int32[2], the rover's initial ``(x, y)``.
      half_efficiency: float32, the distance at which a check is right w.p. 3/4.
      exit_reward, good_reward, bad_penalty, off_grid_penalty, no_rock_penalty:
        float32 magnitudes (10, 10, 10, 100, 100).
    Static:
      size: n. num_rocks: k. discount: γ.
      legal_moves_only: when ``True``, ``legal_actions`` masks the moves that
        would leave the grid other than east, and ``SAMPLE`` where there is no
        rock (all actions remain valid inputs; this only guides planners and the
        random policy). Default ``False``: every action is legal.
    """

    rock_positions: jax.Array
    start: jax.Array
    half_efficiency: jax.Array
    exit_reward: jax.Array
    good_reward: jax.Array
    bad_penalty: jax.Array
    off_grid_penalty: jax.Array
    no_rock_penalty: jax.Array
    size: int = static_field()
    num_rocks: int = static_field()
    discount: float = static_field(default=0.95)
    legal_moves_only: bool = static_field(default=False)

    # ----- sizes --------------------------------------------------------------
    @property
    def num_actions(self) -> int:
        return CHECK_0 + self.num_rocks

    @property
    def num_obs(self) -> int:
        return 3

    @property
    def num_states(self) -> int:
        """``n * n * 2**k`` non-terminal states plus one terminal state."""
        return self.size * self.size * (2 ** self.num_rocks) + 1

    # ----- helpers --------------------------------------------------------------
    def _rock_here(self, position: jax.Array) -> jax.Array:
        """bool[k]: rock ``i`` lies at ``position``."""
        return jnp.all(self.rock_positions == position[None, :], axis=-1)

    def _move(self, state: RockSampleState, action: jax.Array):
        """(target int32[2], is_move, inside, exits) of ``action`` from ``state``."""
        a = jnp.asarray(action, jnp.int32)
        is_move = a < SAMPLE
        d = jnp.asarray(_MOVES)[jnp.clip(a, 0, 3)]
        target = state.position + d
        inside = jnp.all((target >= 0) & (target < self.size))
        exits = is_move & (a == EAST) & (target[0] >= self.size)
        return target, is_move, inside, exits

    def _next(self, state: RockSampleState, action: jax.Array) -> RockSampleState:
        """The deterministic successor of ``state`` under ``action``."""
        a = jnp.asarray(action, jnp.int32)
        target, is_move, inside, exits = self._move(state, a)
        pos2 = jnp.where(is_move & inside, target, state.position)
        sampled = (a == SAMPLE) & self._rock_here(state.position)
        rocks2 = state.rocks & ~sampled
        term = jnp.asarray(state.terminal, bool)
        return RockSampleState(
            position=jnp.where(term, state.position, pos2).astype(jnp.int32),
            rocks=jnp.where(term, state.rocks, rocks2),
            terminal=term | exits,
        )

    def check_accuracy(self, position: jax.Array, rock: jax.Array) -> jax.Array:
        """float32: probability that ``CHECK_rock`` from ``position`` is correct,
        ``(1 + 2^(-d / half_efficiency)) / 2``."""
        diff = (self.rock_positions[rock] - position).astype(jnp.float32)
        d = jnp.sqrt(jnp.sum(diff * diff))
        return 0.5 * (1.0 + jnp.exp2(-d / self.half_efficiency))

    # ----- generative interface -----------------------------------------------
    def init_state(self, key: jax.Array) -> RockSampleState:
        rocks = jax.random.bernoulli(key, 0.5, (self.num_rocks,))
        return RockSampleState(jnp.asarray(self.start, jnp.int32), rocks, jnp.asarray(False))

    def transition(self, key: jax.Array, state: RockSampleState, action: jax.Array) -> RockSampleState:
        """Deterministic; ``key`` is unused."""
        del key
        check_action(action, self.num_actions)
        return self._next(state, action)

    def observe(self, key: jax.Array, next_state: RockSampleState, action: jax.Array) -> jax.Array:
        """int32 in {0 none, 1 good, 2 bad}; only ``CHECK_i`` is informative."""
        a = jnp.asarray(action, jnp.int32)
        i = jnp.clip(a - CHECK_0, 0, self.num_rocks - 1)
        correct = jax.random.bernoulli(key, self.check_accuracy(next_state.position, i))
        says_good = next_state.rocks[i] == correct
        o = jnp.where(says_good, OBS_GOOD, OBS_BAD)
        informative = (a >= CHECK_0) & ~jnp.asarray(next_state.terminal, bool)
        return jnp.where(informative, o, OBS_NONE).astype(jnp.int32)

    def reward(self, state: RockSampleState, action: jax.Array, next_state: RockSampleState) -> jax.Array:
        """float32 ``R(s, a)`` (it does not depend on ``next_state``); 0 from the terminal state."""
        del next_state
        check_action(action, self.num_actions)
        a = jnp.asarray(action, jnp.int32)
        _, is_move, inside, exits = self._move(state, a)
        here = self._rock_here(state.position)
        r_move = jnp.where(exits, self.exit_reward, jnp.where(inside, 0.0, -self.off_grid_penalty))
        r_sample = jnp.where(jnp.any(here),
                             jnp.where(jnp.any(here & state.rocks), self.good_reward, -self.bad_penalty),
                             -self.no_rock_penalty)
        r = jnp.where(is_move, r_move, jnp.where(a == SAMPLE, r_sample, 0.0))
        return jnp.where(state.terminal, 0.0, r).astype(jnp.float32)

    def is_terminal(self, state: RockSampleState) -> jax.Array:
        return jnp.asarray(state.terminal, bool)

    def step(self, key, state, action):
        check_action(action, self.num_actions)
        return super().step(key, state, action)

    def legal_actions(self, state: RockSampleState) -> jax.Array:
        """bool[5 + k]; all ``True`` unless ``legal_moves_only`` (see the class doc)."""
        if not self.legal_moves_only:
            return jnp.ones((self.num_actions,), bool)
        targets = state.position[None, :] + jnp.asarray(_MOVES)
        inside = jnp.all((targets >= 0) & (targets < self.size), axis=-1)
        moves = inside.at[EAST].set(True)
        sample = jnp.any(self._rock_here(state.position))
        checks = jnp.ones((self.num_rocks,), bool)
        return jnp.concatenate([moves, sample[None], checks])

    def obs_key(self, observation: jax.Array) -> jax.Array:
        return jnp.asarray(observation, jnp.int32)

    # ----- explicit interface ---------------------------------------------------
    def init_log_prob(self, state: RockSampleState) -> jax.Array:
        at_start = jnp.all(state.position == self.start) & ~jnp.asarray(state.terminal, bool)
        return jnp.where(at_start, self.num_rocks * _LOG_HALF, -jnp.inf).astype(jnp.float32)

    def transition_log_prob(self, next_state: RockSampleState, state: RockSampleState,
                            action: jax.Array) -> jax.Array:
        """0 for the deterministic successor, ``-inf`` otherwise (terminal states
        are all equal)."""
        nxt = self._next(state, action)
        same = (~next_state.terminal & jnp.all(next_state.position == nxt.position)
                & jnp.all(next_state.rocks == nxt.rocks))
        ok = jnp.where(nxt.terminal, jnp.asarray(next_state.terminal, bool), same)
        return jnp.where(ok, 0.0, -jnp.inf).astype(jnp.float32)

    def obs_log_prob(self, observation: jax.Array, next_state: RockSampleState,
                     action: jax.Array) -> jax.Array:
        a = jnp.asarray(action, jnp.int32)
        o = jnp.asarray(observation, jnp.int32)
        i = jnp.clip(a - CHECK_0, 0, self.num_rocks - 1)
        p = self.check_accuracy(next_state.position, i)
        truth = jnp.where(next_state.rocks[i], OBS_GOOD, OBS_BAD)
        p_check = jnp.where(o == truth, p, jnp.where(o == OBS_NONE, 0.0, 1.0 - p))
        informative = (a >= CHECK_0) & ~jnp.asarray(next_state.terminal, bool)
        prob = jnp.where(informative, p_check, jnp.where(o == OBS_NONE, 1.0, 0.0))
        return jnp.log(prob).astype(jnp.float32)

    def transition_support(self, state: RockSampleState,
                           action: jax.Array) -> tuple[RockSampleState, jax.Array]:
        """``(next states with leading axis 1, float32[1] = [1.0])``: the one
        successor (the transition is deterministic), for
        :func:`~pomdpjax.models.sparse.tabulate_sparse`."""
        nxt = self._next(state, action)
        return jax.tree_util.tree_map(lambda x: x[None], nxt), jnp.ones((1,), jnp.float32)

    def state_index(self, state: RockSampleState) -> jax.Array:
        """int32 index of ``state`` in ``enumerate_states()``:
        ``(y * n + x) * 2**k + Σ_i rocks[i] 2**i``, the terminal state last."""
        cell = state.position[1] * self.size + state.position[0]
        bits = jnp.sum(state.rocks.astype(jnp.int32) << jnp.arange(self.num_rocks, dtype=jnp.int32))
        return jnp.where(state.terminal, self.num_states - 1,
                         cell * (2 ** self.num_rocks) + bits).astype(jnp.int32)

    def enumerate_states(self) -> RockSampleState:
        """Every state, stacked (leading axis ``num_states``), in ``state_index`` order.

        The terminal representative (last) has position ``(n - 1, 0)`` and no good rocks.
        """
        n, k = self.size, self.num_rocks
        idx = np.arange(n * n * 2 ** k)
        cell, bits = idx // 2 ** k, idx % 2 ** k
        pos = np.stack([cell % n, cell // n], axis=-1).astype(np.int32)
        rocks = ((bits[:, None] >> np.arange(k)[None, :]) & 1).astype(bool)
        pos = np.concatenate([pos, [[n - 1, 0]]]).astype(np.int32)
        rocks = np.concatenate([rocks, np.zeros((1, k), bool)])
        term = np.zeros(pos.shape[0], bool)
        term[-1] = True
        return RockSampleState(jnp.asarray(pos), jnp.asarray(rocks), jnp.asarray(term))

    def as_tabular(self):
        """Dense :class:`~pomdpjax.models.tabular.TabularPOMDP` (states in
        ``state_index`` order, observations 0/1/2, actions as above).

        Raises:
          ValueError: when ``num_states > MAX_TABULAR_STATES`` (2048).
        """
        if self.num_states > MAX_TABULAR_STATES:
            raise ValueError(
                f"RockSample({self.size}, {self.num_rocks}) has {self.num_states} states: "
                f"as_tabular supports at most {MAX_TABULAR_STATES} (use a particle belief "
                "or a smaller instance such as rocksample-4-2)")
        from pomdpjax.models.tabular import tabulate

        return tabulate(self, num_obs=3)

    def as_sparse_tabular(self):
        """:class:`~pomdpjax.models.sparse.SparseTabularPOMDP` of any size (states in
        ``state_index`` order, one successor per row), built without an ``S x S``
        array: the model offline solvers use where :meth:`as_tabular` refuses the
        size (:func:`~pomdpjax.solvers.alpha.linear_model`). RockSample(11, 11),
        247,809 states and 16 actions, takes about 60 MB."""
        from pomdpjax.models.sparse import tabulate_sparse

        return tabulate_sparse(self, num_obs=3)

    @property
    def action_names(self) -> tuple[str, ...]:
        return ("north", "south", "east", "west", "sample") + tuple(
            f"check_{i}" for i in range(self.num_rocks))


def random_layout(n: int, k: int, seed: int) -> tuple[tuple[int, int], np.ndarray]:
    """``(start, rocks int32[k, 2])``: start ``(0, n // 2)``, ``k`` distinct rock
    cells other than the start, drawn with ``numpy.random.default_rng(seed)``."""
    start = (0, n // 2)
    cells = [(x, y) for y in range(n) for x in range(n) if (x, y) != start]
    rng = np.random.default_rng(seed)
    pick = rng.choice(len(cells), size=k, replace=False)
    return start, np.asarray([cells[i] for i in sorted(pick)], np.int32)


def make_rocksample(
    n: int = 7,
    k: int = 8,
    *,
    seed: int = 0,
    rocks: Sequence[Sequence[int]] | None = None,
    start: Sequence[int] | None = None,
    half_efficiency: float = 20.0,
    discount: float = 0.95,
    legal_moves_only: bool = False,
    exit_reward: float = 10.0,
    good_reward: float = 10.0,
    bad_penalty: float = 10.0,
    off_grid_penalty: float = 100.0,
    no_rock_penalty: float = 100.0,
) -> RockSample:
    """Build RockSample(n, k).

    Args:
      n: grid side (>= 1). k: number of rocks (1 <= k <= n * n - 1).
      seed: layout seed, used only when ``(n, k)`` has no standard layout and
        ``rocks`` is not given.
      rocks: optional explicit ``[(x, y), ...]`` of length k (distinct, inside the grid).
      start: optional ``(x, y)``; default the standard one, else ``(0, n // 2)``.
      half_efficiency: > 0, the sensor's half-efficiency distance (20).
      discount: γ in (0, 1].
      legal_moves_only: see :class:`RockSample`.

    Raises:
      ValueError: naming the argument and what was expected.
    """
    n, k = int(n), int(k)
    if n < 1:
        raise ValueError(f"n (grid size) must be >= 1, got {n}")
    if k < 1 or k > n * n - 1:
        raise ValueError(f"k (number of rocks) must be in [1, {n * n - 1}] for n={n}, got {k}")
    if rocks is None:
        if (n, k) in STANDARD_LAYOUTS:
            std_start, std_rocks = STANDARD_LAYOUTS[(n, k)]
            rocks_arr = np.asarray(std_rocks, np.int32)
            start = std_start if start is None else start
        else:
            rnd_start, rocks_arr = random_layout(n, k, seed)
            start = rnd_start if start is None else start
    else:
        rocks_arr = np.asarray(rocks, np.int32)
    if start is None:
        start = (0, n // 2)
    start_arr = np.asarray(start, np.int32)
    if rocks_arr.shape != (k, 2):
        raise ValueError(f"rocks must have shape [k={k}, 2] ((x, y) per rock), got {rocks_arr.shape}")
    bad = np.argwhere((rocks_arr < 0) | (rocks_arr >= n))
    if bad.size:
        i = int(bad[0, 0])
        raise ValueError(f"rocks[{i}] = {tuple(rocks_arr[i].tolist())} is off the grid: expected 0 <= x, y < {n}")
    for i in range(k):
        for j in range(i):
            if np.all(rocks_arr[i] == rocks_arr[j]):
                raise ValueError(f"rocks[{i}] = {tuple(rocks_arr[i].tolist())} repeats rocks[{j}]: expected distinct cells")
    if start_arr.shape != (2,) or np.any((start_arr < 0) | (start_arr >= n)):
        raise ValueError(f"start must be (x, y) with 0 <= x, y < {n}, got {tuple(np.ravel(start_arr).tolist())}")
    if not half_efficiency > 0:
        raise ValueError(f"half_efficiency must be > 0, got {half_efficiency}")
    if not 0.0 < float(discount) <= 1.0:
        raise ValueError(f"discount must be in (0, 1], got {discount}")
    f = lambda v: jnp.asarray(v, jnp.float32)
    return RockSample(
        rock_positions=jnp.asarray(rocks_arr), start=jnp.asarray(start_arr),
        half_efficiency=f(half_efficiency), exit_reward=f(exit_reward), good_reward=f(good_reward),
        bad_penalty=f(bad_penalty), off_grid_penalty=f(off_grid_penalty),
        no_rock_penalty=f(no_rock_penalty), size=n, num_rocks=k, discount=float(discount),
        legal_moves_only=bool(legal_moves_only))



# ----------------------------------------------------------------------------------
# domain knowledge for tree search (optional; Silver & Veness 2010's preferred actions)
# ----------------------------------------------------------------------------------
@pytree_dataclass
class KnowledgeState:
    """A RockSample state plus what the agent's own history says about each rock.

    Attributes:
      base: the :class:`RockSampleState`.
      count: int32[k], good checks minus bad checks of each rock so far.
      measured: int32[k], checks of each rock so far.
      collected: bool[k], the rock was sampled.
    """

    base: RockSampleState
    count: jax.Array
    measured: jax.Array
    collected: jax.Array


@pytree_dataclass
class RockSampleKnowledge(POMDP):
    """RockSample whose state carries the history statistics of POMCP's C++
    RockSample (Silver & Veness 2010): same dynamics, rewards and observations as
    ``base``; the extra fields are functions of the actions and observations only
    (never of the hidden rocks), so a planner may read them like the history.
    Use it as the *agent* model (the environment stays the plain
    :class:`RockSample`); see :func:`smart_rollout`.
    """

    base: RockSample
    discount: float = static_field(default=0.95)

    @property
    def num_actions(self) -> int:
        return self.base.num_actions

    @property
    def num_obs(self) -> int:
        return 3

    def init_state(self, key: jax.Array) -> KnowledgeState:
        k = self.base.num_rocks
        z = jnp.zeros((k,), jnp.int32)
        return KnowledgeState(self.base.init_state(key), z, z, jnp.zeros((k,), bool))

    def _know(self, state: KnowledgeState, action: jax.Array, obs: jax.Array) -> KnowledgeState:
        a = jnp.asarray(action, jnp.int32)
        k = self.base.num_rocks
        onehot = jnp.arange(k) == (a - CHECK_0)
        checked = onehot & (obs != OBS_NONE)
        delta = jnp.where(obs == OBS_GOOD, 1, -1)
        here = self.base._rock_here(state.base.position)
        return state.count + jnp.where(checked, delta, 0), state.measured + checked, \
            state.collected | (here & (a == SAMPLE) & ~state.base.terminal)

    def transition(self, key, state, action):
        raise NotImplementedError("RockSampleKnowledge is generative only: use step")

    def step(self, key, state: KnowledgeState, action):
        out = self.base.step(key, state.base, action)
        count, measured, collected = self._know(state, action, out.observation)
        return out._replace(next_state=KnowledgeState(out.next_state, count, measured, collected))

    def reward(self, state, action, next_state):
        return self.base.reward(state.base, action, next_state.base)

    def is_terminal(self, state: KnowledgeState) -> jax.Array:
        return self.base.is_terminal(state.base)

    def legal_actions(self, state: KnowledgeState) -> jax.Array:
        """bool[5 + k]: the base model's legal actions; when the base has
        ``legal_moves_only``, also no ``SAMPLE`` on a rock already collected and no
        ``CHECK_i`` of a collected rock (the agent knows both are worthless: a
        collected rock is bad), as POMCP's C++ RockSample ``GenerateLegal``."""
        legal = jnp.asarray(self.base.legal_actions(state.base), bool)
        if not self.base.legal_moves_only:
            return legal
        here = self.base._rock_here(state.base.position)
        sample_ok = ~jnp.any(here & state.collected)
        known = jnp.concatenate([jnp.ones((SAMPLE,), bool), sample_ok[None], ~state.collected])
        return legal & known

    def obs_key(self, observation: jax.Array) -> jax.Array:
        return jnp.asarray(observation, jnp.int32)


def with_knowledge(model: RockSample) -> RockSampleKnowledge:
    """The agent model of :class:`RockSampleKnowledge` over ``model``."""
    return RockSampleKnowledge(model, discount=float(model.discount))


def preferred_actions(model: RockSampleKnowledge, state: KnowledgeState) -> jax.Array:
    """bool[A]: Silver & Veness's preferred actions (POMCP's ``GeneratePreferred``).

    SAMPLE on an uncollected rock with more good than bad checks; else, if every
    uncollected rock has more bad than good checks, EAST; else the moves towards
    the uncollected rocks not rated bad (``count >= 0``), and CHECK_i for
    uncollected rocks checked fewer than 5 times with ``|count| < 2``. Reads only
    the history fields and the rover's position. Falls back to the legal actions
    when none is preferred.
    """
    b = state.base
    legal = jnp.asarray(model.legal_actions(state), bool)
    here = model.base._rock_here(b.position)
    sample = jnp.any(here & ~state.collected & (state.count > 0))
    live = ~state.collected & (state.count >= 0)
    rp = jnp.asarray(model.base.rock_positions, jnp.int32)
    dx, dy = rp[:, 0] - b.position[0], rp[:, 1] - b.position[1]
    all_bad = ~jnp.any(live)
    moves = jnp.stack([jnp.any(live & (dy < 0)), jnp.any(live & (dy > 0)),
                       jnp.any(live & (dx > 0)), jnp.any(live & (dx < 0))])
    checks = ~state.collected & (state.measured < 5) & (jnp.abs(state.count) < 2)
    a_n = model.num_actions
    pref = jnp.concatenate([moves, jnp.zeros((1,), bool), checks])
    only = lambda a: jnp.zeros((a_n,), bool).at[a].set(True)
    pref = jnp.where(all_bad, only(EAST), pref)
    pref = jnp.where(sample, only(SAMPLE), pref)
    pref = pref & legal
    return jnp.where(pref.any(), pref, legal)


def smart_rollout(model: RockSampleKnowledge):
    """``(key, state) -> int32``: uniform over :func:`preferred_actions` (POMCP's
    "smart" RockSample rollout), for ``rollout_policy``."""

    def policy(key, state):
        return legal_uniform_action(key, preferred_actions(model, state))

    return policy


def knowledge(model: RockSample) -> tuple[RockSampleKnowledge, Any]:
    """The registry's domain-knowledge hook (``pomdpjax eval --rollout knowledge``).

    Returns ``(agent_model, rollout_policy)``: the agent plans on
    :func:`with_knowledge` of ``model`` with ``legal_moves_only=True`` (its tree never
    expands a move off the grid or a sample off a rock: rules the agent knows, so
    the environment's penalties for them are never incurred) and rolls out with
    :func:`smart_rollout`. The environment keeps ``model``.
    """
    if not isinstance(model, RockSample):
        raise TypeError(f"model must be a RockSample, got {type(model).__name__}")
    agent = with_knowledge(replace(model, legal_moves_only=True))
    return agent, smart_rollout(agent)


# ----------------------------------------------------------------------------------
# the exact belief (the posterior over the rocks is a product of Bernoullis)
# ----------------------------------------------------------------------------------
@pytree_dataclass
class RockBelief(Belief):
    """RockSample's exact belief: the rover's position (and, for the knowledge model,
    the history statistics) is known, and the rocks are independent Bernoullis.

    The prior makes the rocks independent, a check of rock ``i`` depends on rock
    ``i`` only and sampling makes the rock bad, so the posterior stays a product:
    Bayes' rule updates one probability per check. Exact, where a particle set
    drifts with every resampling; ``k`` floats, where a histogram over the
    ``n^2 2^k + 1`` states needs 12,545 for RockSample(7, 8).

    Works with :class:`RockSample` and :class:`RockSampleKnowledge` (the model
    passed to ``update`` must be the one whose states ``known`` holds).

    Attributes:
      known: the state's known part, a :class:`RockSampleState` or
        :class:`KnowledgeState` (its ``rocks`` field is not read).
      p_good: float32[k], the probability that each rock is good.
      obs_prob: float32 scalar, the probability the belief gave the last
        observation before the update (``1`` at the start; ``0`` means the
        observation was impossible and ``p_good`` was left unchanged).
    """

    known: Any
    p_good: jax.Array
    obs_prob: jax.Array

    @classmethod
    def from_model(cls, model: "RockSample | RockSampleKnowledge") -> "RockBelief":
        """The initial belief: the start cell, every rock good w.p. 1/2."""
        base = model.base if isinstance(model, RockSampleKnowledge) else model
        if not isinstance(base, RockSample):
            raise TypeError(f"model must be a RockSample or RockSampleKnowledge, got {type(model).__name__}")
        known = model.init_state(jax.random.key(0))
        p = jnp.full((base.num_rocks,), 0.5, jnp.float32)
        return cls(known, p, jnp.ones((), jnp.float32))

    def sample(self, key: jax.Array) -> Any:
        """A state with rocks drawn from ``p_good`` (the known part as it is)."""
        rocks = jax.random.uniform(key, self.p_good.shape) < self.p_good
        if isinstance(self.known, KnowledgeState):
            return replace(self.known, base=replace(self.known.base, rocks=rocks))
        return replace(self.known, rocks=rocks)

    def update(self, key: jax.Array, model: Any, action: jax.Array, observation: Any) -> "RockBelief":
        """Bayes' rule after ``action`` and ``observation`` (``key`` unused)."""
        del key
        knows = isinstance(self.known, KnowledgeState)
        if knows != isinstance(model, RockSampleKnowledge):
            raise TypeError("RockBelief.update: the belief was built for "
                            f"{'RockSampleKnowledge' if knows else 'RockSample'}, "
                            f"got model {type(model).__name__}")
        base = model.base if knows else model
        a = jnp.asarray(action, jnp.int32)
        o = jnp.asarray(observation, jnp.int32)
        s = self.known.base if knows else self.known
        k = base.num_rocks
        nxt = base._next(s, a)
        i = jnp.clip(a - CHECK_0, 0, k - 1)
        informative = (a >= CHECK_0) & ~jnp.asarray(nxt.terminal, bool)
        acc = base.check_accuracy(nxt.position, i)
        p = self.p_good[i]
        lik_good = jnp.where(o == OBS_GOOD, acc, jnp.where(o == OBS_BAD, 1.0 - acc, 0.0))
        lik_bad = jnp.where(o == OBS_GOOD, 1.0 - acc, jnp.where(o == OBS_BAD, acc, 0.0))
        evidence_check = p * lik_good + (1.0 - p) * lik_bad
        obs_prob = jnp.where(informative, evidence_check, (o == OBS_NONE).astype(jnp.float32))
        post = p * lik_good / jnp.where(evidence_check > 0, evidence_check, 1.0)
        onehot = jnp.arange(k) == i
        p_new = jnp.where(informative & (evidence_check > 0) & onehot, post, self.p_good)
        sampled = (a == SAMPLE) & base._rock_here(s.position) & ~jnp.asarray(s.terminal, bool)
        p_new = jnp.where(sampled, 0.0, p_new).astype(jnp.float32)
        nb = nxt                      # its rocks field is not read (``sample`` redraws it)
        if knows:
            count, measured, collected = model._know(self.known, a, o)
            nb = KnowledgeState(nb, count, measured, collected)
        return RockBelief(nb, p_new, obs_prob.astype(jnp.float32))
