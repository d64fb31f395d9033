"""The control loop split in two halves, agent and environment, stepped from the host.

:func:`pomdpjax.run_episode` runs the whole loop (plan, act, environment step,
belief update) as one ``lax.scan``. A robot runs it one step at a time: the agent
plans, the action goes out on a topic, the observation comes back on another, the
agent updates its belief. :class:`AgentLoop` and :class:`EnvLoop` are the two halves,
each with its step functions jit-compiled once, and they use the episode runner's
key schedule (:func:`split_keys`), so an episode stepped through them, in one
process (:func:`reference_episode`) or over ROS (the nodes of this package), has
the actions, observations and rewards of ``run_episode`` with the same key.

Nothing here imports ROS. State is immutable: :class:`AgentState` and
:class:`EnvState` are returned anew by each step.
"""
from __future__ import annotations

from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from pomdpjax._episode import _action_spec, _checked_action, check_count, check_models_match

__all__ = ["EpisodeKeys", "episode_key", "split_keys", "AgentState", "AgentLoop", "EnvState",
           "EnvLoop", "SetupError", "build_agent", "build_env", "reference_episode",
           "belief_summary", "observation_structure"]


class EpisodeKeys(NamedTuple):
    """The keys of one episode, laid out as :func:`pomdpjax.run_episode` lays them out.

    ``state`` draws the initial state (environment side), ``belief`` the initial
    belief and ``planner_init`` the planner's state (agent side); step ``t`` uses
    ``fold_in(plan, t)`` to plan and ``fold_in(update, t)`` to update the belief
    (agent side) and ``fold_in(env, t)`` for the environment's step.
    """

    state: jax.Array
    belief: jax.Array
    planner_init: jax.Array
    plan: jax.Array
    env: jax.Array
    update: jax.Array


def episode_key(seed: int, episode: int = 0) -> jax.Array:
    """``fold_in(jax.random.key(seed), episode)``: episode ``episode`` of
    ``evaluate(jax.random.key(seed), ...)`` and of ``python -m pomdpjax eval --seed seed``.

    Raises:
      ValueError: ``seed`` or ``episode`` is not an integer, or ``episode < 0``.
    """
    for name, v in (("seed", seed), ("episode", episode)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)):
            raise ValueError(f"{name} must be an integer, got {v!r}")
    if episode < 0:
        raise ValueError(f"episode must be >= 0, got {episode}")
    return jax.random.fold_in(jax.random.key(int(seed)), int(episode))


def split_keys(key: jax.Array) -> EpisodeKeys:
    """The episode runner's split of ``key`` (``pomdpjax._episode._episode_start``):
    ``(state, belief, planner_init, loop) = split(key, 4)`` and
    ``(plan, env, update) = split(loop, 3)``."""
    k_state, k_belief, k_pinit, k_loop = jax.random.split(key, 4)
    k_plan, k_env, k_upd = jax.random.split(k_loop, 3)
    return EpisodeKeys(k_state, k_belief, k_pinit, k_plan, k_env, k_upd)


def observation_structure(model: Any) -> Any:
    """The observation pytree of ``model.step`` as ``jax.ShapeDtypeStruct`` leaves
    (nothing runs): what an agent expects on its observation topic."""
    a = _action_spec(model)
    a0 = jnp.zeros((), jnp.int32) if a is None else a.zeros()
    return jax.eval_shape(lambda k: model.step(k, model.init_state(k), a0).observation,
                          jax.random.key(0))


class AgentState(NamedTuple):
    """The agent's side of the loop carry: its belief and its planner's state."""

    belief: Any
    planner_state: Any


class EnvState(NamedTuple):
    """The environment's side of the loop carry: the true state and whether it is terminal."""

    state: Any
    done: bool


def _scalar_info(info: Any) -> dict:
    if not isinstance(info, dict):
        return {}
    return {k: jnp.asarray(v, jnp.float32) for k, v in info.items()
            if hasattr(v, "shape") and jnp.ndim(v) == 0}


class AgentLoop:
    """The agent's half of the control loop: model, initial belief and planner, with
    ``plan`` and ``update`` each jit-compiled once.

    ``plan(t, s)`` is ``planner.plan(fold_in(keys.plan, t), model, belief, ps)`` with
    the action checked against the model's action spec as the episode runner checks
    it (clipped into range); ``update(t, s, action, obs)`` is
    ``planner.update(fold_in(keys.update, t), ...)``: the episode runner's step.

    Args:
      key: the episode's key (:func:`episode_key`); split with :func:`split_keys`.
      model: the agent's model.
      belief0: the initial belief, or a function ``key -> belief``.
      planner: a :class:`pomdpjax.policies.Planner`.
    """

    def __init__(self, key: jax.Array, model: Any, belief0: Any, planner: Any):
        self.keys = split_keys(key)
        self.model, self.belief0, self.planner = model, belief0, planner
        spec = _action_spec(model)

        def plan(k, t, belief, ps):
            a, ps2, info = planner.plan(jax.random.fold_in(k, t), model, belief, ps)
            a, bad = _checked_action(a, spec)
            return a, ps2, _scalar_info(info), bad

        def update(k, t, belief, ps, action, obs):
            return planner.update(jax.random.fold_in(k, t), model, belief, ps, action, obs)

        self._plan, self._update = jax.jit(plan), jax.jit(update)

    def start(self) -> AgentState:
        """The belief from ``keys.belief`` and the planner's state from ``keys.planner_init``."""
        b = self.belief0(self.keys.belief) if callable(self.belief0) else self.belief0
        return AgentState(b, self.planner.init(self.keys.planner_init, self.model, b))

    def plan(self, t: int, s: AgentState) -> tuple[jax.Array, AgentState, dict, bool]:
        """``(action, state with the planner's new state, scalar info, action was out of
        range)`` for step ``t``; the belief is unchanged until :meth:`update`."""
        a, ps, info, bad = self._plan(self.keys.plan, jnp.uint32(t), s.belief, s.planner_state)
        return a, AgentState(s.belief, ps), info, bool(bad)

    def update(self, t: int, s: AgentState, action: Any, observation: Any) -> AgentState:
        """The belief and planner state after ``action`` (as :meth:`plan` returned it)
        and ``observation`` (a pytree of :func:`observation_structure`) at step ``t``."""
        b, ps = self._update(self.keys.update, jnp.uint32(t), s.belief, s.planner_state,
                             action, observation)
        return AgentState(b, ps)

    def warm_up(self, s: AgentState) -> None:
        """Compile ``plan`` and ``update`` now (results discarded), so the first step
        of the loop does not wait for the compiler."""
        a, s2, _, _ = self.plan(0, s)
        obs = jax.tree_util.tree_map(lambda x: jnp.zeros(x.shape, x.dtype),
                                     observation_structure(self.model))
        jax.block_until_ready(self.update(0, s2, a, obs))


class EnvLoop:
    """The environment's half of the control loop: the true model, its initial state
    from ``keys.state`` and ``step(t, s, action)`` = ``model.step(fold_in(keys.env, t),
    state, action)`` (jit-compiled once), with the action checked against the model's
    action spec as the episode runner checks it.

    Args:
      key: the episode's key (:func:`episode_key`).
      model: the environment's model.
    """

    def __init__(self, key: jax.Array, model: Any):
        self.keys = split_keys(key)
        self.model = model
        spec = _action_spec(model)

        def step(k, t, state, action):
            a, _ = _checked_action(action, spec)
            out = model.step(jax.random.fold_in(k, t), state, a)
            return (out.next_state, out.observation, jnp.asarray(out.reward, jnp.float32),
                    jnp.asarray(out.done, bool))

        self._step = jax.jit(step)
        self.action_spec = spec

    def start(self) -> EnvState:
        """The initial state and whether it is terminal."""
        st = self.model.init_state(self.keys.state)
        return EnvState(st, bool(self.model.is_terminal(st)))

    def step(self, t: int, s: EnvState, action: Any) -> tuple[EnvState, Any, float]:
        """``(new state, observation pytree, reward)`` of step ``t``."""
        st, obs, r, done = self._step(self.keys.env, jnp.uint32(t), s.state, action)
        return EnvState(st, bool(done)), obs, float(r)

    def warm_up(self, s: EnvState) -> None:
        """Compile ``step`` now (result discarded)."""
        a = jnp.zeros((), jnp.int32) if self.action_spec is None else self.action_spec.zeros()
        jax.block_until_ready(self.step(0, s, a)[1])


class SetupError(ValueError):
    """An agent or environment that cannot be built; ``what`` names the input at fault:
    ``"env"``, ``"solver"`` or ``"settings"``."""

    def __init__(self, what: str, message: str):
        self.what = what
        super().__init__(message)


def _make_model(env: str) -> Any:
    from pomdpjax import envs

    if not isinstance(env, str):
        raise SetupError("env", f"expected a registry name (a string), got {env!r}")
    try:
        return envs.make(env)
    except ValueError as e:
        raise SetupError("env", str(e)) from None


def build_agent(env: str, solver: str, settings: dict | None, key: jax.Array) -> AgentLoop:
    """The agent of registry environment ``env`` as ``python -m pomdpjax eval`` builds
    it: the environment's agent model (:func:`pomdpjax.envs.make_agent`), its default
    initial belief (:func:`pomdpjax.envs.make_belief`) and the planner
    ``make_solver(solver, agent_model, settings)``.

    Raises:
      SetupError: unknown environment or solver (the valid names are listed), an
        unknown, misspelt or invalid setting (naming it), or a solver that cannot
        run on the model; ``what`` says which.
    """
    from pomdpjax import envs
    from pomdpjax.solvers.registry import make_solver, solver_spec
    from pomdpjax.solvers.settings import SettingsError

    model = _make_model(env)
    try:
        solver_spec(solver)
    except ValueError as e:
        raise SetupError("solver", str(e)) from None
    agent = envs.make_agent(env, model)
    try:
        planner = make_solver(solver, agent, dict(settings or {}))
    except SettingsError as e:
        raise SetupError("settings", str(e)) from None
    except (NotImplementedError, TypeError, ValueError) as e:
        raise SetupError("solver", f"{solver} cannot run on {env}: {e}") from None
    return AgentLoop(key, agent, lambda k: envs.make_belief(env, k, agent), planner)


def build_env(env: str, key: jax.Array) -> EnvLoop:
    """The environment of registry name ``env`` (:func:`pomdpjax.envs.make`).

    Raises:
      SetupError: unknown environment (the valid names are listed).
    """
    return EnvLoop(key, _make_model(env))


def reference_episode(agent: AgentLoop, env: EnvLoop, max_steps: int,
                      on_step: Callable[[int, AgentState], None] | None = None) -> dict:
    """One episode stepped from the host through ``agent`` and ``env``, in one process:
    what the ROS nodes do, without ROS.

    It stops after ``max_steps`` steps or at a terminal state; the steps it takes are
    those of :func:`pomdpjax.run_episode` with the same key and models (the agent and
    the environment built from the same key).

    Returns:
      dict with ``actions`` (list of ints or nested lists), ``rewards`` (list of
      float), ``observations`` (list of observation pytrees), ``beliefs`` (list of
      :func:`belief_summary` after each update), ``steps`` and ``terminated``.
    """
    T = check_count("max_steps", max_steps)
    check_models_match(env.model, agent.model)
    s, e = agent.start(), env.start()
    out = {"actions": [], "rewards": [], "observations": [], "beliefs": []}
    t = 0
    while t < T and not e.done:
        a, s, _, _ = agent.plan(t, s)
        e, obs, r = env.step(t, e, a)
        s = agent.update(t, s, a, obs)
        out["actions"].append(np.asarray(a).tolist())
        out["rewards"].append(r)
        out["observations"].append(obs)
        out["beliefs"].append(belief_summary(s.belief))
        if on_step is not None:
            on_step(t, s)
        t += 1
    return {**out, "steps": t, "terminated": e.done}


def belief_summary(belief: Any) -> dict:
    """A JSON-ready summary of a belief, for the belief topic.

    * ``Histogram``: ``{"kind": "histogram", "most_likely": i, "probability": p}``
      (the index of the most likely enumerated state and its probability);
    * ``ObjectHistograms`` (object search): ``{"kind": "objects", "most_likely": [i per
      object], "probability": [p per object]}``, the per-object maps;
    * ``Gaussian``: ``{"kind": "gaussian", "mean": [...], "variance": [...]}``;
    * ``Particles`` / ``WeightedParticles``: ``{"kind": "particles", "num_particles": N}``;
    * anything else: ``{"kind": <type name>}``.
    """
    from pomdpjax.beliefs import Gaussian, Histogram, Particles, WeightedParticles
    from pomdpjax.beliefs.objects import ObjectHistograms

    if isinstance(belief, (Histogram, ObjectHistograms)):
        p = np.asarray(belief.probs, np.float64)
        kind = "histogram" if isinstance(belief, Histogram) else "objects"
        return {"kind": kind, "most_likely": np.argmax(p, axis=-1).tolist(),
                "probability": np.max(p, axis=-1).tolist()}
    if isinstance(belief, Gaussian):
        return {"kind": "gaussian", "mean": np.asarray(belief.mean, np.float64).tolist(),
                "variance": np.diag(np.asarray(belief.cov, np.float64)).tolist()}
    if isinstance(belief, (Particles, WeightedParticles)):
        return {"kind": "particles", "num_particles": int(belief.num_particles)}
    return {"kind": type(belief).__name__}
