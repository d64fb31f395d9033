"""Sub Hunt: an own ship hunts a submarine that crosses a square sea.

Source followed: SubHunt.jl (Z. Sunberg; ``src/SubHunt.jl``, ``enums.jl``,
``spaces_and_distributions.jl``, ``transition.jl``, ``observation.jl``), the
problem of the POMCPOW paper (Sunberg & Kochenderfer, ICAPS 2018). Its constants
are the defaults here: ``size = 20``, ``ownspeed = 3``, ``kill_radius = 2``,
``p_aware_kill = 0.6``, ``passive_detect_radius = 3``, ``passive_std = 5``,
``passive_detected_std = 0.5``, ``active_std = 0.5``, γ = 0.99.

Coordinates are the file's, ``1 .. size`` on each axis. Directions ``0 N (0, +1),
1 E (+1, 0), 2 S (0, -1), 3 W (-1, 0)``.

* State (:class:`SubState`): own position, target position (``int32[2]`` each),
  the target's goal direction (``int32`` 0..3), ``aware`` (the target heard a
  ping) and ``killed`` (the file's ``END_KILL``).
* Actions (``int32``): ``0..3`` move the own ship ``ownspeed`` cells that way
  (clamped to the sea), ``4 PING`` (stay; the target becomes aware, the
  observation is active), ``5 ENGAGE`` (stay; fire).
* Target: moves towards its goal edge: ``+2 dir`` w.p. 1/2, ``dir + left`` and
  ``dir + right`` w.p. 1/4 each (clamped). ENGAGE with the target within
  ``kill_radius`` (Euclidean, before the move) kills it surely when unaware and
  w.p. ``p_aware_kill`` when aware (otherwise the target moves as usual).
* Reward: +100 on entering the killed state, else 0.
* Terminal: killed, or the target on its goal edge (``y == size`` for N,
  ``x == size`` for E, ``y == 1`` for S, ``x == 1`` for W).
* Initial state: own ship at ``(round(size / 2),) * 2``, goal uniform, the target
  uniform along the edge opposite its goal, unaware.
* Observation ``float32[8]``, one reading per 45° beam (beam ``i`` covers bearings
  ``(45 i, 45 (i + 1)]`` degrees counter-clockwise from +x; a bearing of 0 is beam
  7, as the file's ``(0, 2π]`` convention gives). Relative position ``d = target -
  own``, distance ``|d|``. After PING: the beam holding ``d`` reads
  ``N(|d|, active_std²)``, the others ``N(size, active_std²)``. Otherwise, within
  ``passive_detect_radius`` the beam holding ``d`` reads ``N(|d|,
  passive_detected_std²)`` and every other beam ``N(passive_detect_radius,
  passive_std²)``; beyond it every beam reads ``N(passive_detect_radius,
  passive_std²)``.

``obs_key`` bins each reading as SubHunt.jl's ``DSubHuntPOMDP`` does:
``floor(o_i / obs_bin)`` (``obs_bin`` static, 1.0; :meth:`SubHunt.obs_bins`, clipped
to ±2^30), and the key is the scalar :func:`hash_bins` of the eight bins, so POMCP /
PO-UCT branch on binned observations (two distinct bin vectors share a key with
probability about 2^-32).
"""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from pomdpjax.envs._mdp_tables import table_leaf, table_policy
from pomdpjax.models.protocol import POMDP, check_action, is_concrete
from pomdpjax.models.specs import Box
from pomdpjax.pytree import pytree_dataclass, static_field

__all__ = ["SubHunt", "SubState", "make_subhunt", "beam_index", "hash_bins", "DIRS", "PING",
           "ENGAGE", "NORTH", "EAST", "SOUTH", "WEST", "TARGET_MOVE_PROBS", "mdp_q_values",
           "mdp_values", "mdp_leaf", "mdp_policy"]

NORTH, EAST, SOUTH, WEST, PING, ENGAGE = 0, 1, 2, 3, 4, 5
ACTIONS = ("north", "east", "south", "west", "ping", "engage")
#: int32[4, 2]: the unit step of each direction ``(dx, dy)``.
DIRS = np.array([[0, 1], [1, 0], [0, -1], [-1, 0]], np.int32)
#: The probabilities of :meth:`SubHunt.target_moves`' three successors.
TARGET_MOVE_PROBS = (0.5, 0.25, 0.25)
_TARGET_CDF = tuple(float(c) for c in np.cumsum(TARGET_MOVE_PROBS)[:-1])
_LOG_SQRT_2PI = float(0.5 * np.log(2 * np.pi))
_KEY_LIMIT = float(2 ** 30)


def hash_bins(bins: jax.Array) -> jax.Array:
    """int32: a 32-bit FNV-1a hash of the int32 vector ``bins`` (wrapping
    arithmetic), the scalar ``obs_key`` of a binned vector observation. Equal bins
    give equal keys; distinct bins collide with probability about 2^-32."""
    words = jax.lax.bitcast_convert_type(jnp.asarray(bins, jnp.int32), jnp.uint32)

    def mix(h, w):
        return (h ^ w) * jnp.uint32(16777619), None

    flat = words.reshape(-1)
    h, _ = jax.lax.scan(mix, jnp.uint32(2166136261), flat, unroll=max(flat.shape[0], 1))
    return jax.lax.bitcast_convert_type(h, jnp.int32)


def beam_index(rel: jax.Array) -> jax.Array:
    """int32 in [0, 8): the 45° beam holding the bearing of ``rel = (x, y)``.

    Beam ``i`` covers bearings in ``(45 i, 45 (i + 1)]`` degrees, measured
    counter-clockwise from +x in ``(0, 360]``, so a bearing of exactly 0 (and the
    zero vector) is beam 7. Decided by sign and magnitude comparisons only, so
    bearings on a beam edge (integer offsets such as ``(1, 1)`` or ``(0, 2)``) go
    to the beam the definition says, with no rounding of an ``atan2``.
    """
    x, y = rel[0], rel[1]
    conds = jnp.stack([
        (x > 0) & (y > 0) & (y <= x),        # (0, 45]
        (y > 0) & (x >= 0) & (x < y),        # (45, 90]
        (x < 0) & (y > 0) & (y >= -x),       # (90, 135]
        (x < 0) & (y >= 0) & (y < -x),       # (135, 180]
        (x < 0) & (y < 0) & (y >= x),        # (180, 225]
        (y < 0) & (x <= 0) & (y < x),        # (225, 270]
        (x > 0) & (y < 0) & (y <= -x),       # (270, 315]
        jnp.asarray(True),                   # (315, 360] and the zero vector
    ])
    return jnp.argmax(conds).astype(jnp.int32)


@pytree_dataclass
class SubState:
    """A Sub Hunt state.

    Attributes:
      own: int32[2], the own ship's ``(x, y)`` in ``1 .. size``.
      target: int32[2], the submarine's ``(x, y)``.
      goal: int32, the submarine's direction (0 N, 1 E, 2 S, 3 W).
      aware: bool, the submarine has heard a ping.
      killed: bool, the submarine is destroyed (terminal).
    """

    own: jax.Array
    target: jax.Array
    goal: jax.Array
    aware: jax.Array
    killed: jax.Array


@pytree_dataclass
class SubHunt(POMDP):
    """Sub Hunt (see the module docstring).

    Attributes (float32 leaves): kill_radius, p_aware_kill, passive_detect_radius,
    passive_std, passive_detected_std, active_std, kill_reward (100). Static: size
    (20), ownspeed (3), discount (0.99), obs_bin (1.0).
    """

    kill_radius: jax.Array
    p_aware_kill: jax.Array
    passive_detect_radius: jax.Array
    passive_std: jax.Array
    passive_detected_std: jax.Array
    active_std: jax.Array
    kill_reward: jax.Array
    size: int = static_field(default=20)
    ownspeed: int = static_field(default=3)
    discount: float = static_field(default=0.99)
    obs_bin: float = static_field(default=1.0)

    num_actions = 6

    @property
    def observation_spec(self) -> Box:
        """``Box((8,), float32)``: eight unbounded beam readings."""
        return Box((8,), jnp.float32)

    def _clamp(self, pos: jax.Array) -> jax.Array:
        return jnp.clip(pos, 1, self.size).astype(jnp.int32)

    def reached_goal(self, state: SubState) -> jax.Array:
        """bool: the target is on its goal edge."""
        d = jnp.asarray(DIRS)[state.goal]
        progress = jnp.sum(d * state.target)
        return jnp.where(jnp.sum(d) == 1, progress == self.size, progress == -1)

    def own_move(self, own: jax.Array, action: jax.Array) -> jax.Array:
        """int32[2]: the own ship after ``action``: ``ownspeed`` cells in a move's
        direction (clamped to the sea); PING and ENGAGE stay."""
        a = jnp.asarray(action, jnp.int32)
        move = jnp.asarray(DIRS)[jnp.clip(a, 0, 3)] * self.ownspeed
        return jnp.where(a < PING, self._clamp(own + move), own).astype(jnp.int32)

    def target_moves(self, state: SubState) -> jax.Array:
        """int32[3, 2]: the target's three successors (``+2 dir``, ``dir + left``,
        ``dir + right``), drawn w.p. :data:`TARGET_MOVE_PROBS` (1/2, 1/4, 1/4)."""
        dirs = jnp.asarray(DIRS)
        g = state.goal
        d, left, right = dirs[g], dirs[(g + 3) % 4], dirs[(g + 1) % 4]
        return jax.vmap(self._clamp)(state.target + jnp.stack([2 * d, d + left, d + right]))

    def kill_probability(self, state: SubState, action: jax.Array) -> jax.Array:
        """float32: the chance that ``action`` kills the target from ``state``."""
        rel = (state.target - state.own).astype(jnp.float32)
        near = jnp.sqrt(jnp.sum(rel * rel)) <= self.kill_radius
        pk = jnp.where(state.aware, self.p_aware_kill, 1.0)
        return jnp.where((jnp.asarray(action) == ENGAGE) & near, pk, 0.0).astype(jnp.float32)

    def paper_leaf(self, solver: str) -> dict:
        """The POMCPOW paper's leaf estimator of ``solver`` on this model, as widening
        settings: ``pomcpow``: ``{"leaf_value": mdp_leaf(self)}``; ``pft``:
        ``{"rollout_policy": mdp_policy(self)}`` (value iteration on the host); ``{}``
        for another solver or a traced model."""
        if solver not in ("pomcpow", "pft") or not is_concrete(self.kill_radius):
            return {}
        q = mdp_q_values(self)
        return ({"leaf_value": mdp_leaf(self, q)} if solver == "pomcpow"
                else {"rollout_policy": mdp_policy(self, q)})

    # ----- generative interface ------------------------------------------------------
    def init_state(self, key: jax.Array) -> SubState:
        k_g, k_s = jax.random.split(key)
        mid = int(np.round(self.size / 2))
        goal = jax.random.randint(k_g, (), 0, 4, dtype=jnp.int32)
        start = jax.random.randint(k_s, (), 1, self.size + 1, dtype=jnp.int32)
        d = jnp.asarray(DIRS)[goal]
        edge_y = jnp.where(d[1] > 0, 1, self.size)
        edge_x = jnp.where(d[0] > 0, 1, self.size)
        target = jnp.where(d[0] == 0, jnp.stack([start, edge_y]), jnp.stack([edge_x, start]))
        return SubState(jnp.full((2,), mid, jnp.int32), target.astype(jnp.int32), goal,
                        jnp.asarray(False), jnp.asarray(False))

    def transition(self, key: jax.Array, state: SubState, action: jax.Array) -> SubState:
        check_action(action, self.num_actions)
        a = jnp.asarray(action, jnp.int32)
        k_kill, k_move = jax.random.split(key)
        own = self.own_move(state.own, a)
        aware = state.aware | (a == PING)
        kill = jax.random.uniform(k_kill) < self.kill_probability(state, a)
        u = jax.random.uniform(k_move)
        pick = jnp.sum(u >= jnp.asarray(_TARGET_CDF)).astype(jnp.int32)
        target = self.target_moves(state)[pick]
        nxt = SubState(own, target, state.goal, aware, kill)
        done = self.is_terminal(state)
        return jax.tree_util.tree_map(lambda old, new: jnp.where(done, old, new), state, nxt)

    def obs_params(self, next_state: SubState, action: jax.Array) -> tuple[jax.Array, jax.Array]:
        """(mean float32[8], std float32[8]) of the beam readings (module docstring)."""
        rel = (next_state.target - next_state.own).astype(jnp.float32)
        dist = jnp.sqrt(jnp.sum(rel * rel))
        ping = jnp.asarray(action) == PING
        on_beam = (jnp.arange(8) == beam_index(rel)) & (ping | (dist <= self.passive_detect_radius))
        base_mean = jnp.where(ping, float(self.size), self.passive_detect_radius)
        base_std = jnp.where(ping, self.active_std, self.passive_std)
        beam_std = jnp.where(ping, self.active_std, self.passive_detected_std)
        mean = jnp.where(on_beam, dist, base_mean)
        std = jnp.where(on_beam, beam_std, base_std)
        return mean.astype(jnp.float32), std.astype(jnp.float32)

    def observe(self, key: jax.Array, next_state: SubState, action: jax.Array) -> jax.Array:
        mean, std = self.obs_params(next_state, action)
        return (mean + std * jax.random.normal(key, (8,), jnp.float32)).astype(jnp.float32)

    def reward(self, state: SubState, action: jax.Array, next_state: SubState) -> jax.Array:
        """``kill_reward`` on entering the killed state, else 0 (0 from a terminal state)."""
        check_action(action, self.num_actions)
        r = jnp.where(next_state.killed & ~state.killed, self.kill_reward, 0.0)
        return jnp.where(self.is_terminal(state), 0.0, r).astype(jnp.float32)

    def is_terminal(self, state: SubState) -> jax.Array:
        return jnp.asarray(state.killed, bool) | self.reached_goal(state)

    def step(self, key, state, action):
        check_action(action, self.num_actions)
        return super().step(key, state, action)

    def obs_bins(self, observation: jax.Array) -> jax.Array:
        """int32[8]: ``floor(o_i / obs_bin)`` per beam (clipped to ±2^30)."""
        b = jnp.floor(jnp.asarray(observation, jnp.float32) / self.obs_bin)
        return jnp.clip(b, -_KEY_LIMIT, _KEY_LIMIT).astype(jnp.int32)

    def obs_key(self, observation: jax.Array) -> jax.Array:
        """int32: :func:`hash_bins` of :meth:`obs_bins`."""
        return hash_bins(self.obs_bins(observation))

    # ----- explicit interface ------------------------------------------------------------
    def obs_log_prob(self, observation: jax.Array, next_state: SubState,
            action: jax.Array) -> jax.Array:
        """Sum over the beams of the Gaussian log densities."""
        mean, std = self.obs_params(next_state, action)
        z = (jnp.asarray(observation, jnp.float32) - mean) / std
        return jnp.sum(-0.5 * z * z - jnp.log(std) - _LOG_SQRT_2PI).astype(jnp.float32)


def make_subhunt(size: int = 20, ownspeed: int = 3, kill_radius: float = 2.0,
                 p_aware_kill: float = 0.6, passive_detect_radius: float = 3.0,
                 passive_std: float = 5.0, passive_detected_std: float = 0.5,
                 active_std: float = 0.5, kill_reward: float = 100.0, discount: float = 0.99,
                 obs_bin: float = 1.0) -> SubHunt:
    """Build Sub Hunt; the defaults are SubHunt.jl's.

    Raises:
      ValueError: naming the argument: ``size`` not an int >= 2, ``ownspeed`` not
        a positive int, a standard deviation or ``obs_bin`` not > 0,
        ``p_aware_kill`` outside [0, 1], ``discount`` outside (0, 1].
    """
    for name, v, low in (("size", size, 2), ("ownspeed", ownspeed, 1)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < low:
            raise ValueError(f"{name} must be an int >= {low}, got {v!r}")
    for name, v in (("passive_std", passive_std), ("passive_detected_std", passive_detected_std),
                    ("active_std", active_std), ("obs_bin", obs_bin)):
        if is_concrete(v) and not np.all(np.asarray(v, np.float64) > 0):
            raise ValueError(f"{name} must be > 0, got {v}")
    if is_concrete(p_aware_kill) and not np.all((np.asarray(p_aware_kill) >= 0)
                                                & (np.asarray(p_aware_kill) <= 1)):
        raise ValueError(f"p_aware_kill must be a probability in [0, 1], got {p_aware_kill}")
    if not 0.0 < float(discount) <= 1.0:
        raise ValueError(f"discount must be in (0, 1], got {discount}")
    f = lambda v: jnp.asarray(v, jnp.float32)  # noqa: E731
    return SubHunt(f(kill_radius), f(p_aware_kill), f(passive_detect_radius), f(passive_std),
                   f(passive_detected_std), f(active_std), f(kill_reward), size=int(size),
                   ownspeed=int(ownspeed), discount=float(discount), obs_bin=float(obs_bin))


# ----- the fully observable MDP (leaf values and rollout policies) ----------------------
def _pos_index(model: SubHunt, pos: jax.Array) -> jax.Array:
    """int32: ``(x - 1) size + (y - 1)`` of ``pos`` (int32[..., 2]), clipped to the sea."""
    p = jnp.clip(pos, 1, model.size) - 1
    return (p[..., 0] * model.size + p[..., 1]).astype(jnp.int32)


def _mdp_tables(model: SubHunt) -> tuple[np.ndarray, ...]:
    """The model's own moves over every position: own_next int32[P, 6], target_next
    int32[P, 4, 3], kill float32[P, P, 2] (ENGAGE's kill probability by own, target,
    aware) and done bool[P, 4] (target on its goal edge), ``P = size²``."""
    n = model.size
    p = np.arange(n * n)
    pos = jnp.asarray(np.stack([p // n + 1, p % n + 1], -1), jnp.int32)
    acts = jnp.arange(model.num_actions, dtype=jnp.int32)
    goals = jnp.arange(4, dtype=jnp.int32)
    f = jnp.asarray(False)

    def st(own, target, goal, aware):
        return SubState(own, target, goal, aware, f)

    @jax.jit
    def tables(m):
        own = jax.vmap(lambda o: jax.vmap(lambda a: _pos_index(m, m.own_move(o, a)))(acts))(pos)
        tgt = jax.vmap(lambda t: jax.vmap(lambda g: _pos_index(
            m, m.target_moves(st(t, t, g, f))))(goals))(pos)
        done = jax.vmap(lambda t: jax.vmap(lambda g: m.reached_goal(st(t, t, g, f)))(goals))(pos)
        kill = jax.vmap(lambda o: jax.vmap(lambda t: jax.vmap(lambda w: m.kill_probability(
            st(o, t, goals[0], w), ENGAGE))(jnp.asarray([False, True])))(pos))(pos)
        return own, tgt, kill, done

    return tuple(np.asarray(x) for x in tables(model))


def mdp_q_values(model: SubHunt, tol: float = 1e-6, max_iters: int = 5000) -> jax.Array:
    """The fully observable MDP's optimal Q of every live state and action, by value
    iteration (float64 NumPy over all states at once) from the model's own
    :meth:`SubHunt.own_move`, :meth:`SubHunt.target_moves` (w.p.
    :data:`TARGET_MOVE_PROBS`), :meth:`SubHunt.kill_probability` and
    :meth:`SubHunt.reached_goal`; PING makes the target aware; a kill pays
    ``kill_reward``; killed and goal states are worth 0.

    Returns:
      float32[P, P, 4, 2, 6], ``P = size²``: ``Q[own, target, goal, aware, action]``,
      positions indexed ``(x - 1) size + (y - 1)``.

    Raises:
      ValueError: ``tol`` not > 0 or ``max_iters`` not a positive int.
      RuntimeError: the sweeps did not reach ``tol`` within ``max_iters``.
    """
    if not float(tol) > 0:
        raise ValueError(f"tol must be > 0, got {tol}")
    if isinstance(max_iters, bool) or not isinstance(max_iters, int) or max_iters <= 0:
        raise ValueError(f"max_iters must be a positive int, got {max_iters!r}")
    own_next, tgt_next, kill, done = _mdp_tables(model)
    n_pos = own_next.shape[0]
    # (target, goal) flattened; tg_next[k]: the k-th successor's flat (target, goal).
    tg_next = [(tgt_next[..., k] * 4 + np.arange(4)[None, :]).reshape(-1) for k in range(3)]
    kill = kill.astype(np.float64)[:, :, None, :]                     # [P, P, 1, 2]
    live = ~done[None, :, :, None]                                     # [1, P, 4, 1]
    gamma, reward = float(model.discount), float(model.kill_reward)
    shape = (n_pos, n_pos, 4, 2)

    def backup(v):
        """Q's pieces from V: gamma E[V'] and the actions' Q, float64[P, P, 4, 2] each."""
        vr = v.reshape(n_pos, n_pos * 4, 2)
        ev = gamma * sum(pk * np.take(vr, tg_next[k], axis=1)
                         for k, pk in enumerate(TARGET_MOVE_PROBS)).reshape(shape)
        moves = [np.take(ev, own_next[:, a], axis=0) for a in range(4)]
        ping = np.broadcast_to(ev[..., 1:], shape)
        return moves + [ping, kill * reward + (1.0 - kill) * ev]

    v = np.zeros(shape)
    for _ in range(max_iters):
        qs = backup(v)
        v_new = qs[0]
        for qa in qs[1:]:
            v_new = np.maximum(v_new, qa)
        v_new = np.where(live, v_new, 0.0)
        delta = np.max(np.abs(v_new - v))
        v = v_new
        if delta < tol:
            q = np.where(live[..., None], np.stack(backup(v), -1), 0.0)
            return jnp.asarray(q, jnp.float32)
    raise RuntimeError(f"Sub Hunt value iteration did not reach tol={tol} in "
                       f"max_iters={max_iters} sweeps (last change {delta:.3g})")


def mdp_values(model: SubHunt, q: jax.Array | None = None) -> jax.Array:
    """float32[P, P, 4, 2]: the fully observable MDP's optimal value ``V[own, target,
    goal, aware]`` (``max_a`` of :func:`mdp_q_values`, or of ``q`` when given)."""
    q = mdp_q_values(model) if q is None else jnp.asarray(q, jnp.float32)
    return jnp.max(q, axis=-1)


def _lookup(model: SubHunt, table: jax.Array, state: SubState) -> jax.Array:
    return table[_pos_index(model, state.own), _pos_index(model, state.target),
                 jnp.clip(state.goal, 0, 3), state.aware.astype(jnp.int32)]


def mdp_leaf(model: SubHunt, q: jax.Array | None = None):
    """``(state, steps_left) -> float32``: the MDP value of ``state`` (0 when
    terminal; ``steps_left`` ignored, as POMCPOW.jl's ``FOValue``), for the widening
    solvers' ``leaf_value`` setting."""
    return table_leaf(mdp_values(model, q), functools.partial(_lookup, model),
                      model.is_terminal)


def mdp_policy(model: SubHunt, q: jax.Array | None = None):
    """``(key, state) -> int32 action``: greedy on the MDP's Q (the QMDP policy on a
    known state; ties to the lowest action; ``key`` unused), for ``rollout_policy``."""
    q = mdp_q_values(model) if q is None else jnp.asarray(q, jnp.float32)
    return table_policy(q, functools.partial(_lookup, model))
