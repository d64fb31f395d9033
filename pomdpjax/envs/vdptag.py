"""VDP Tag: tag a target that drifts along a Van der Pol oscillator's flow.

Source followed: VDPTag2.jl (Z. Sunberg; ``src/VDPTag2.jl``, ``rk4.jl``,
``barriers.jl``, ``initial.jl``, ``discretized.jl``), with the POMCPOW paper's
(Sunberg & Kochenderfer, ICAPS 2018) setting
``VDPTagPOMDP(mdp=VDPTagMDP(barriers=CardinalBarriers(0.2, 2.8)))``. Its constants
are the defaults here: ``mu = 2``, ``dt = 0.1``, ``step_size = 0.5``,
``agent_speed = 1``, ``tag_radius = 0.1``, ``tag_reward = 100``, ``step_cost = 1``,
``pos_std = 0.05``, ``meas_cost = 5``, ``active_meas_std = 0.1``,
``meas_std = 5``, γ = 0.95.

* State (:class:`VDPTagState`): ``agent`` and ``target`` positions, ``float32[2]``.
* Target: ``round(step_size / dt)`` classic RK4 steps of ``dt`` of the Van der Pol
  flow ``(ẋ, ẏ) = (mu (x - x³/3 - y), x / mu)``, then ``N(0, pos_std² I)`` noise.
* Agent: moves ``agent_speed * step_size`` at the action's angle; with barriers on,
  a move that would cross one of the four segments from ``barrier_start * u`` to
  ``(barrier_start + barrier_len) * u`` (``u`` = ±x, ±y) stops just short of it.
* Actions: continuous, ``float32[2] = (angle, look)`` in the box ``[0, 2π] x [0,
  1]`` (:attr:`VDPTag.action_spec`); ``look >= 0.5`` takes the active measurement
  (the file's ``TagAction(look, angle)``). With ``num_angles = n > 0`` (static)
  the actions are instead the ``2n`` integers of the file's
  ``ADiscreteVDPTagPOMDP``: ``i < n`` moves at angle ``(i + 0.5) 2π / n``, ``i >=
  n`` moves at angle ``(i - n + 0.5) 2π / n`` and looks.
* Reward: ``tag_reward`` when ``|agent' - target'| < tag_radius``, else
  ``-step_cost``; minus ``meas_cost`` when looking.
* Terminal: ``|agent - target| < tag_radius``.
* Initial state: agent at the origin, target uniform on ``[-4, 4]²``.
* Observation ``float32[8]``: the beam holding the bearing of ``target' - agent'``
  (beams of 45°, :func:`pomdpjax.envs.subhunt.beam_index`) reads ``N(dist,
  active_meas_std²)`` when looking and ``N(dist, meas_std²)`` otherwise; every
  other beam reads ``N(1, meas_std²)``.

``obs_key`` bins each reading as the file's ``AODiscreteVDPTagPOMDP``:
``floor(o_i / obs_bin)`` with ``obs_bin = 0.5`` (static; :meth:`VDPTag.obs_bins`,
clipped to ±2^30); the key is the scalar
:func:`~pomdpjax.envs.subhunt.hash_bins` of the eight bins.
"""
from __future__ import annotations

import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from pomdpjax.envs.subhunt import beam_index, hash_bins
from pomdpjax.models.protocol import POMDP, ContinuousActionsError, check_action, is_concrete
from pomdpjax.models.specs import Box, Discrete
from pomdpjax.pytree import pytree_dataclass, static_field

__all__ = ["VDPTag", "VDPTagState", "make_vdptag", "vdp_dynamics", "barrier_stop", "to_next_ml",
           "root_to_next_ml"]

_LOG_SQRT_2PI = float(0.5 * np.log(2 * np.pi))
_KEY_LIMIT = float(2 ** 30)
#: Fraction of a move kept back from a barrier it would cross (float32 safe).
BARRIER_GAP = 1e-5


@pytree_dataclass
class VDPTagState:
    """A VDP Tag state.

    Attributes:
      agent: float32[2], the agent's position.
      target: float32[2], the target's position.
    """

    agent: jax.Array
    target: jax.Array


def vdp_dynamics(mu: jax.Array, pos: jax.Array) -> jax.Array:
    """float32[2]: the Van der Pol vector field ``(mu (x - x³/3 - y), x / mu)``."""
    x, y = pos[0], pos[1]
    return jnp.stack([mu * (x - x ** 3 / 3.0 - y), x / mu])


def _cross(a: jax.Array, b: jax.Array) -> jax.Array:
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def barrier_stop(start: jax.Array, length: jax.Array, origin: jax.Array,
                 delta: jax.Array) -> jax.Array:
    """float32[2]: ``origin + f * delta`` where ``f`` is 1, or, when the move
    crosses a barrier segment ``[start u, (start + length) u]`` (``u`` the four
    unit axes), the fraction to the first crossing less :data:`BARRIER_GAP`."""
    units = jnp.asarray([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.0, -1.0]], jnp.float32)
    p, r = start * units, length * units                             # [4, 2]
    rxs = _cross(r, delta[None, :])
    qmp = origin[None, :] - p
    ok = jnp.abs(rxs) > 1e-8
    safe = jnp.where(ok, rxs, 1.0)
    u = _cross(qmp, r) / safe
    t = _cross(qmp, delta[None, :]) / safe
    hit = ok & (u >= 0.0) & (u <= 1.0) & (t >= 0.0) & (t <= 1.0)
    first = jnp.min(jnp.where(hit, u, jnp.inf))
    frac = jnp.where(jnp.isfinite(first), jnp.maximum(first - BARRIER_GAP, 0.0), 1.0)
    return (origin + frac * delta).astype(jnp.float32)


@pytree_dataclass
class VDPTag(POMDP):
    """VDP Tag (see the module docstring).

    Attributes (float32 leaves): mu, agent_speed, dt, step_size, tag_radius,
    tag_reward, step_cost, pos_std, meas_cost, active_meas_std, meas_std,
    barrier_start, barrier_len. Static: discount (0.95), num_steps (RK4 steps per
    move, ``round(step_size / dt)`` = 5), barriers (True), num_angles (0:
    continuous actions), obs_bin (0.5).
    """

    mu: jax.Array
    agent_speed: jax.Array
    dt: jax.Array
    step_size: jax.Array
    tag_radius: jax.Array
    tag_reward: jax.Array
    step_cost: jax.Array
    pos_std: jax.Array
    meas_cost: jax.Array
    active_meas_std: jax.Array
    meas_std: jax.Array
    barrier_start: jax.Array
    barrier_len: jax.Array
    discount: float = static_field(default=0.95)
    num_steps: int = static_field(default=5)
    barriers: bool = static_field(default=True)
    num_angles: int = static_field(default=0)
    obs_bin: float = static_field(default=0.5)

    @property
    def num_actions(self) -> int:
        """``2 num_angles`` for the discretised variant; continuous VDP Tag has none."""
        if self.num_angles <= 0:
            raise ContinuousActionsError("VDPTag with continuous actions has no num_actions; "
                                         "read action_spec (or build it with num_angles > 0)")
        return 2 * self.num_angles

    @property
    def action_spec(self) -> Discrete | Box:
        """``Box((2,), float32, (0, 0), (2π, 1))`` (angle, look), or
        ``Discrete(2 num_angles)``."""
        if self.num_angles > 0:
            return Discrete(2 * self.num_angles)
        return Box((2,), jnp.float32, (0.0, 0.0), (2 * math.pi, 1.0))

    @property
    def observation_spec(self) -> Box:
        """``Box((8,), float32)``: eight unbounded beam readings."""
        return Box((8,), jnp.float32)

    def decode_action(self, action: jax.Array) -> tuple[jax.Array, jax.Array]:
        """(angle float32, look bool) of an action of either kind."""
        if self.num_angles > 0:
            a = jnp.asarray(action, jnp.int32)
            n = self.num_angles
            angle = ((a % n).astype(jnp.float32) + 0.5) * (2 * math.pi / n)
            return angle, a >= n
        a = jnp.asarray(action, jnp.float32)
        return a[0], a[1] >= 0.5

    def next_ml_target(self, target: jax.Array) -> jax.Array:
        """float32[2]: ``num_steps`` RK4 steps of ``dt`` of the Van der Pol flow."""
        h = self.dt

        def rk4(pos, _):
            k1 = vdp_dynamics(self.mu, pos)
            k2 = vdp_dynamics(self.mu, pos + h / 2 * k1)
            k3 = vdp_dynamics(self.mu, pos + h / 2 * k2)
            k4 = vdp_dynamics(self.mu, pos + h * k3)
            return pos + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4), None

        out, _ = jax.lax.scan(rk4, jnp.asarray(target, jnp.float32), None, length=self.num_steps)
        return out.astype(jnp.float32)

    def _tagged(self, state: VDPTagState) -> jax.Array:
        d = state.agent - state.target
        return jnp.sqrt(jnp.sum(d * d)) < self.tag_radius

    def paper_leaf(self, solver: str) -> dict:
        """The POMCPOW paper's leaf estimator of ``solver`` on this model, as widening
        settings: ``{"rollout_policy": to_next_ml(self)}`` for ``pomcpow`` and
        ``pft``, ``{}`` for another solver."""
        return {"rollout_policy": to_next_ml(self)} if solver in ("pomcpow", "pft") else {}

    def paper_root_action(self, solver: str):
        """The POMCPOW paper's first root action of ``solver`` on this model:
        :func:`root_to_next_ml` for ``pomcpow`` and ``pft`` (its
        ``RootToNextMLFirst``), ``None`` for another solver."""
        return root_to_next_ml(self) if solver in ("pomcpow", "pft") else None

    # ----- generative interface ------------------------------------------------------
    def init_state(self, key: jax.Array) -> VDPTagState:
        target = jax.random.uniform(key, (2,), jnp.float32, -4.0, 4.0)
        return VDPTagState(jnp.zeros((2,), jnp.float32), target)

    def transition(self, key: jax.Array, state: VDPTagState, action: jax.Array) -> VDPTagState:
        check_action(action, self.action_spec)
        angle, _ = self.decode_action(action)
        target = self.next_ml_target(state.target) + self.pos_std * jax.random.normal(
            key, (2,), jnp.float32)
        delta = self.agent_speed * self.step_size * jnp.stack([jnp.cos(angle), jnp.sin(angle)])
        if self.barriers:
            agent = barrier_stop(self.barrier_start, self.barrier_len, state.agent, delta)
        else:
            agent = state.agent + delta
        nxt = VDPTagState(agent.astype(jnp.float32), target.astype(jnp.float32))
        done = self.is_terminal(state)
        return jax.tree_util.tree_map(lambda old, new: jnp.where(done, old, new), state, nxt)

    def obs_params(self, next_state: VDPTagState, action: jax.Array) -> tuple[jax.Array, jax.Array]:
        """(mean float32[8], std float32[8]) of the beam readings (module docstring)."""
        _, look = self.decode_action(action)
        rel = next_state.target - next_state.agent
        dist = jnp.sqrt(jnp.sum(rel * rel))
        on_beam = jnp.arange(8) == beam_index(rel)
        mean = jnp.where(on_beam, dist, 1.0)
        std = jnp.where(on_beam & look, self.active_meas_std, self.meas_std)
        return mean.astype(jnp.float32), std.astype(jnp.float32)

    def observe(self, key: jax.Array, next_state: VDPTagState, action: jax.Array) -> jax.Array:
        mean, std = self.obs_params(next_state, action)
        return (mean + std * jax.random.normal(key, (8,), jnp.float32)).astype(jnp.float32)

    def reward(self, state: VDPTagState, action: jax.Array, next_state: VDPTagState) -> jax.Array:
        """``tag_reward`` if ``next_state`` is tagged else ``-step_cost``, minus
        ``meas_cost`` when looking; 0 from a terminal state."""
        check_action(action, self.action_spec)
        _, look = self.decode_action(action)
        r = jnp.where(self._tagged(next_state), self.tag_reward, -self.step_cost)
        r = r - jnp.where(look, self.meas_cost, 0.0)
        return jnp.where(self.is_terminal(state), 0.0, r).astype(jnp.float32)

    def is_terminal(self, state: VDPTagState) -> jax.Array:
        return self._tagged(state)

    def step(self, key, state, action):
        check_action(action, self.action_spec)
        return super().step(key, state, action)

    def legal_actions(self, state: VDPTagState) -> jax.Array:
        """bool[2 num_angles], all True (discretised variant only)."""
        del state
        return jnp.ones((self.num_actions,), bool)

    def obs_bins(self, observation: jax.Array) -> jax.Array:
        """int32[8]: ``floor(o_i / obs_bin)`` per beam (clipped to ±2^30)."""
        b = jnp.floor(jnp.asarray(observation, jnp.float32) / self.obs_bin)
        return jnp.clip(b, -_KEY_LIMIT, _KEY_LIMIT).astype(jnp.int32)

    def obs_key(self, observation: jax.Array) -> jax.Array:
        """int32: :func:`~pomdpjax.envs.subhunt.hash_bins` of :meth:`obs_bins`."""
        return hash_bins(self.obs_bins(observation))

    # ----- explicit interface ------------------------------------------------------------
    def obs_log_prob(self, observation: jax.Array, next_state: VDPTagState,
            action: jax.Array) -> jax.Array:
        """Sum over the beams of the Gaussian log densities."""
        mean, std = self.obs_params(next_state, action)
        z = (jnp.asarray(observation, jnp.float32) - mean) / std
        return jnp.sum(-0.5 * z * z - jnp.log(std) - _LOG_SQRT_2PI).astype(jnp.float32)


def make_vdptag(num_angles: int = 0, barriers: bool = True, mu: float = 2.0,
                agent_speed: float = 1.0, dt: float = 0.1, step_size: float = 0.5,
                tag_radius: float = 0.1, tag_reward: float = 100.0, step_cost: float = 1.0,
                pos_std: float = 0.05, meas_cost: float = 5.0, active_meas_std: float = 0.1,
                meas_std: float = 5.0, barrier_start: float = 0.2, barrier_len: float = 2.8,
                discount: float = 0.95, obs_bin: float = 0.5) -> VDPTag:
    """Build VDP Tag; the defaults are VDPTag2.jl's with the paper's barriers.

    Args:
      num_angles: 0 for continuous ``(angle, look)`` actions; ``n > 0`` for the
        ``2n`` discrete actions of the module docstring.
      barriers: the four cardinal barriers (``barrier_start``, ``barrier_len``).
      others: the constants of the module docstring.

    Raises:
      ValueError: naming the argument: ``num_angles`` not an int >= 0, ``dt``,
        ``step_size``, a standard deviation, ``tag_radius`` or ``obs_bin`` not > 0,
        ``discount`` outside (0, 1].
    """
    if isinstance(num_angles, bool) or not isinstance(num_angles, (int, np.integer)) \
            or num_angles < 0:
        raise ValueError(f"num_angles must be an int >= 0, got {num_angles!r}")
    for name, v in (("dt", dt), ("step_size", step_size), ("tag_radius", tag_radius),
                    ("pos_std", pos_std), ("active_meas_std", active_meas_std),
                    ("meas_std", meas_std), ("obs_bin", obs_bin), ("mu", mu)):
        if is_concrete(v) and not np.all(np.asarray(v, np.float64) > 0):
            raise ValueError(f"{name} must be > 0, got {v}")
    if not 0.0 < float(discount) <= 1.0:
        raise ValueError(f"discount must be in (0, 1], got {discount}")
    num_steps = int(round(float(step_size) / float(dt)))
    if num_steps < 1:
        raise ValueError(f"step_size / dt must round to at least 1, got {step_size} / {dt}")
    f = lambda v: jnp.asarray(v, jnp.float32)  # noqa: E731
    return VDPTag(f(mu), f(agent_speed), f(dt), f(step_size), f(tag_radius), f(tag_reward),
                  f(step_cost), f(pos_std), f(meas_cost), f(active_meas_std), f(meas_std),
                  f(barrier_start), f(barrier_len), discount=float(discount),
                  num_steps=num_steps, barriers=bool(barriers), num_angles=int(num_angles),
                  obs_bin=float(obs_bin))



def to_next_ml(model: VDPTag):
    """VDPTag2.jl's ``ToNextML`` rollout policy, ``(key, state) -> action``: move
    straight at the target's next most likely position
    (:meth:`VDPTag.next_ml_target`), without looking; ``key`` unused.

    Continuous actions: ``float32[2] = (angle, 0)``, the angle of ``next_ml -
    agent`` in ``[0, 2π)``. Discretised (``num_angles = n``): the int32 move (no
    look) whose angle ``(i + 0.5) 2π / n`` is nearest (VDPTag2.jl translates the
    continuous action to the nearest discrete one). For ``rollout_policy``.
    """
    n = int(model.num_angles)
    two_pi = 2.0 * math.pi

    def policy(key: jax.Array, state: VDPTagState) -> jax.Array:
        del key
        diff = model.next_ml_target(state.target) - state.agent
        angle = jnp.mod(jnp.arctan2(diff[1], diff[0]), two_pi)
        if n > 0:
            i = jnp.round(angle / (two_pi / n) - 0.5).astype(jnp.int32)
            return jnp.mod(i, n).astype(jnp.int32)
        return jnp.stack([angle, jnp.zeros_like(angle)]).astype(jnp.float32)
    return policy


def root_to_next_ml(model: VDPTag):
    """The POMCPOW paper's ``RootToNextMLFirst`` root action, ``(key, belief) ->
    action``: :func:`to_next_ml` at the belief's mean state (the mean agent and
    target positions of ``belief.states``, weighted by ``exp(belief.log_weights)``
    where the belief has them; a belief without ``states``: one state drawn with
    ``key``). For a widening search's ``root_action``."""
    policy = to_next_ml(model)

    def root_action(key: jax.Array, belief: Any) -> jax.Array:
        states = getattr(belief, "states", None)
        if states is None:
            return policy(key, belief.sample(key))
        log_w = getattr(belief, "log_weights", None)
        n = jax.tree_util.tree_leaves(states)[0].shape[0]
        w = jnp.full((n,), 1.0 / n, jnp.float32) if log_w is None else jax.nn.softmax(log_w)
        mean = jax.tree_util.tree_map(lambda x: jnp.tensordot(w, x.astype(jnp.float32), 1), states)
        return policy(key, mean)
    return root_action
