"""Object-factored models and beliefs: the factored update against exact joint Bayes,
particles against the histogram, vector observation keys in tree search."""
import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import pomdpjax as pj
from pomdpjax.beliefs.objects import ObjectHistograms, ObjectParticles
from pomdpjax.models.objects import ObjectObservation, ObjectPOMDP, ObjectState
from pomdpjax.pytree import pytree_dataclass, static_field
from pomdpjax.solvers.pouct import pouct
from pomdpjax.solvers.tree import TreeSearchConfig, init_tree, run_simulations

W = 3                      # a 3x3 grid: cells 0..8, cell = y * 3 + x
CELLS = W * W
RIGHT, DOWN, LOOK, GUESS = 0, 1, 2, 3
HIT, FALSE_IN, NULL_IN = 0.8, 0.1, 0.1        # in view: the cell, a random cell, null
NULL_OUT = 0.8                                # out of view: null, else a random cell


def in_view(robot, cell):
    """The robot sees its own cell and the 4-neighbours (no wrap)."""
    rx, ry, cx, cy = robot % W, robot // W, cell % W, cell // W
    return jnp.abs(rx - cx) + jnp.abs(ry - cy) <= 1


@pytree_dataclass
class LookGrid(ObjectPOMDP):
    """A robot on a 3x3 torus (right / down moves) looks for static objects."""

    n: int = static_field(default=2)
    num_actions: int = static_field(default=4)
    discount: float = static_field(default=0.95)

    @property
    def num_objects(self):
        return self.n

    def init_robot(self, key):
        return jnp.int32(0)

    def init_object(self, key, index):
        return jax.random.randint(key, (), 0, CELLS).astype(jnp.int32)

    def init_object_log_prob(self, obj, index):
        return jnp.float32(-np.log(CELLS))

    def robot_transition(self, key, robot, action):
        x, y = robot % W, robot // W
        x = jnp.where(action == RIGHT, (x + 1) % W, x)
        y = jnp.where(action == DOWN, (y + 1) % W, y)
        return (y * W + x).astype(jnp.int32)

    def observe_object(self, key, obj, robot, action):
        k1, k2 = jax.random.split(key)
        u = jax.random.uniform(k1)
        rand = jax.random.randint(k2, (), 0, CELLS)
        seen = in_view(robot, obj)
        z = jnp.where(seen, jnp.where(u < HIT, obj, jnp.where(u < HIT + FALSE_IN, rand, -1)),
                      jnp.where(u < NULL_OUT, -1, rand))
        return jnp.where(action == LOOK, z, -1).astype(jnp.int32)

    def object_obs_log_prob(self, z, obj, robot, action):
        seen = in_view(robot, obj)
        p_cell = jnp.where(seen, FALSE_IN / CELLS + HIT * (z == obj), (1 - NULL_OUT) / CELLS)
        p = jnp.where(z < 0, jnp.where(seen, NULL_IN, NULL_OUT), p_cell)
        p = jnp.where(action == LOOK, p, (z < 0).astype(jnp.float32))
        return jnp.log(p).astype(jnp.float32)

    def enumerate_object_states(self):
        return jnp.arange(CELLS, dtype=jnp.int32)

    def object_index(self, obj):
        return obj

    @property
    def deterministic_objects(self):
        return True

    def reward(self, state, action, next_state):
        hit = jnp.any(next_state.objects == next_state.robot)
        return jnp.where(action == GUESS, jnp.where(hit, 10.0, -10.0), -1.0).astype(jnp.float32)


def _obs_lik_np(z, obj, robot, action):
    """The same observation model written in NumPy (the test's independent truth)."""
    if action != LOOK:
        return 1.0 if z < 0 else 0.0
    seen = abs(robot % W - obj % W) + abs(robot // W - obj // W) <= 1
    if z < 0:
        return NULL_IN if seen else NULL_OUT
    return FALSE_IN / CELLS + HIT * (z == obj) if seen else (1 - NULL_OUT) / CELLS


def _joint_posterior(actions, observations):
    """Exact Bayes over the 81 joint object placements (robot known)."""
    joint = np.full((CELLS, CELLS), 1.0 / CELLS ** 2)
    robot = 0
    for a, z in zip(actions, observations):
        x, y = robot % W, robot // W
        robot = (((y + (a == DOWN)) % W) * W + (x + (a == RIGHT)) % W)
        for c1, c2 in itertools.product(range(CELLS), range(CELLS)):
            joint[c1, c2] *= _obs_lik_np(z[0], c1, robot, a) * _obs_lik_np(z[1], c2, robot, a)
        joint /= joint.sum()
    return joint


# The model is an argument of these jitted steps: every test's LookGrid() shares one
# program each (eager, the steps and updates would dispatch op by op).
_step = jax.jit(lambda m, k, s, a: m.step(k, s, a))
_update = jax.jit(lambda m, b, a, o: b.update(None, m, a, o))
_pupdate = jax.jit(lambda m, p, k, a, o: p.update(k, m, a, o))


def _play(model, key, actions):
    """A true episode: (observations per step, the final histogram belief)."""
    state = ObjectState(jnp.int32(0), jnp.asarray([4, 8], jnp.int32))
    belief = ObjectHistograms.from_model(model)
    obs = []
    for t, a in enumerate(actions):
        out = _step(model, jax.random.fold_in(key, t), state, jnp.int32(a))
        belief = _update(model, belief, jnp.int32(a), out.observation)
        state = out.next_state
        obs.append(tuple(int(v) for v in out.observation.objects))
    return obs, belief


def test_factored_update_equals_joint_bayes():
    model = LookGrid()
    actions = [LOOK, RIGHT, LOOK, DOWN, LOOK, LOOK, RIGHT, LOOK]
    obs, belief = _play(model, jax.random.key(3), actions)
    assert any(z != (-1, -1) for z in obs)                 # the test sees detections
    joint = _joint_posterior(actions, obs)
    factored = np.outer(np.asarray(belief.probs[0]), np.asarray(belief.probs[1]))
    np.testing.assert_allclose(factored, joint, atol=1e-5)
    np.testing.assert_allclose(belief.probs.sum(axis=1), 1.0, atol=1e-5)


def test_impossible_observation_keeps_prediction_not_nan():
    model = LookGrid()
    b = ObjectHistograms.from_model(model)
    z = ObjectObservation(jnp.int32(0), jnp.asarray([3, -1], jnp.int32))   # a cell without Look
    b2 = _update(model, b, jnp.int32(RIGHT), z)
    assert np.isneginf(np.asarray(b2.log_evidence[0])) and np.isfinite(b2.log_evidence[1])
    assert np.all(np.isfinite(np.asarray(b2.probs)))


def test_sample_draws_objects_independently():
    model = LookGrid()
    probs = jnp.zeros((2, CELLS)).at[0, 2].set(0.5).at[0, 7].set(0.5).at[1, 5].set(1.0)
    b = ObjectHistograms.create(jnp.int32(0), probs, model.enumerate_object_states())
    draws = jax.jit(jax.vmap(b.sample))(jax.random.split(jax.random.key(0), 4000)).objects
    assert set(np.unique(draws[:, 0]).tolist()) == {2, 7} and np.all(draws[:, 1] == 5)
    assert abs(float(np.mean(draws[:, 0] == 2)) - 0.5) < 0.03


def test_particles_track_the_histogram():
    model = LookGrid()
    actions = [LOOK, RIGHT, LOOK, DOWN, LOOK]
    obs, hist = _play(model, jax.random.key(3), actions)
    parts = ObjectParticles.from_model(jax.random.key(1), model, 4000)
    robot = jnp.int32(0)
    for t, (a, z) in enumerate(zip(actions, obs)):
        robot = model.robot_transition(None, robot, jnp.int32(a))
        o = ObjectObservation(robot, jnp.asarray(z, jnp.int32))
        parts = _pupdate(model, parts, jax.random.key(10 + t), jnp.int32(a), o)
    freq = jax.jit(jax.vmap(lambda p: jnp.bincount(p, length=CELLS) / p.shape[0]))(parts.particles)
    np.testing.assert_allclose(np.asarray(freq), np.asarray(hist.probs), atol=0.04)
    assert parts.particles.shape == (2, 4000) and np.all(np.isfinite(parts.log_evidence))


def test_bad_input_named():
    model = LookGrid()
    with pytest.raises(ValueError, match="probs"):
        ObjectHistograms.create(jnp.int32(0), jnp.ones((2, CELLS)), model.enumerate_object_states())
    with pytest.raises(ValueError, match="num_particles"):
        ObjectParticles.from_model(jax.random.key(0), model, 0)
    with pytest.raises(TypeError, match="ObjectPOMDP"):
        ObjectHistograms.from_model(pj.make("tiger"))


def test_joint_keys_are_exact_and_tree_branches_on_them():
    model = LookGrid()
    o1 = ObjectObservation(jnp.int32(1), jnp.asarray([2, 5], jnp.int32))
    o2 = ObjectObservation(jnp.int32(1), jnp.asarray([5, 2], jnp.int32))
    assert model.obs_key(o1).shape == (3,)
    assert not np.array_equal(model.obs_key(o1), model.obs_key(o2))
    cfg = TreeSearchConfig(num_sims=300, max_depth=4, exploration_const=10.0, max_obs=64)
    belief = ObjectHistograms.from_model(model)
    tree = init_tree(cfg, model, belief.sample(jax.random.key(0)))
    tree = run_simulations(cfg, model, tree, jax.random.key(1), belief.sample, 0, cfg.num_sims)
    keys = np.asarray(tree.obs_keys[0, LOOK])[np.asarray(tree.children[0, LOOK]) >= 0]
    assert keys.shape[1] == 3 and len(keys) > 3
    assert len({tuple(k) for k in keys}) == len(keys)        # one child per distinct joint obs
    assert int(tree.node_visits[0]) == cfg.num_sims


def test_pouct_episode_with_factored_belief_is_reproducible():
    model = LookGrid()
    planner = pouct(num_sims=100, max_depth=4, exploration_const=10.0, reuse_tree=True)
    belief = ObjectHistograms.from_model(model)
    run = jax.jit(lambda k: pj.run_episode(k, model, model, belief, planner, max_steps=6))
    e1, e2 = run(jax.random.key(5)), run(jax.random.key(5))
    np.testing.assert_array_equal(np.asarray(e1.rewards), np.asarray(e2.rewards))
    np.testing.assert_array_equal(np.asarray(e1.actions), np.asarray(e2.actions))
    assert e1.rewards.shape == (6,)


def test_mos_factored_belief_equals_joint_bayes_on_3x3_with_2_targets():
    """MOS on a 3x3 world with 2 targets: the factored histogram after looks, moves
    and finds equals exact Bayes over the 18 x 18 enumerated joint object states."""
    from pomdpjax.envs import mos

    world = "r..\n.T.\n..T"
    model = mos.make_mos(world, sensor="proximity radius=1.5 occlusion_enabled=False",
                         sigma=0.3, epsilon=0.8, stop_after_finds=False)
    env = mos.environment(model)
    states = model.enumerate_object_states()                      # V = 18
    v = int(states.cell.shape[0])
    pairs = np.array(list(itertools.product(range(v), range(v))))
    joint_objs = jax.tree_util.tree_map(lambda x: jnp.stack([x[pairs[:, 0]], x[pairs[:, 1]]], 1),
                                        states)                   # leaves [V*V, 2]
    prior = jax.vmap(lambda o: model.init_log_prob(ObjectState(model.init_robot(), o)))(joint_objs)
    log_joint = np.asarray(prior, np.float64)
    belief = ObjectHistograms.from_model(model)
    state = env.init_state(jax.random.key(0))

    @jax.jit
    def successors(robot, a):           # int32[V*V]: each joint state's successor's index
        nxt = jax.vmap(lambda o: model.transition(jax.random.key(0), ObjectState(robot, o), a))(joint_objs)
        idx = jax.vmap(jax.vmap(model.object_index))(nxt.objects)
        return idx[:, 0] * v + idx[:, 1]

    @jax.jit
    def likelihood(obs, a):             # float32[V*V]: the joint log-likelihood
        return jax.vmap(lambda o: model.obs_log_prob(obs, ObjectState(obs.robot, o), a))(joint_objs)

    update = jax.jit(lambda b, a, o: b.update(None, model, a, o))
    actions = [mos.LOOK, mos.EAST, mos.LOOK, mos.FIND, mos.SOUTH, mos.LOOK, mos.FIND]
    for t, a in enumerate(actions):
        a = jnp.int32(a)
        out = env.step(jax.random.key(100 + t), state, a)
        moved = np.full(len(pairs), -np.inf)
        np.logaddexp.at(moved, np.asarray(successors(belief.robot, a)), log_joint)
        post = moved + np.asarray(likelihood(out.observation, a), np.float64)
        log_joint = post - np.logaddexp.reduce(post)
        belief = update(belief, a, out.observation)
        state = out.next_state
    joint = np.exp(log_joint).reshape(v, v)
    np.testing.assert_allclose(np.outer(belief.probs[0], belief.probs[1]), joint, atol=1e-5)
    assert bool(np.all(np.asarray(state.objects.found)))         # both finds found a target


def test_mos_packed_keys_are_exact():
    """Two MOS joint observations have the same key exactly when they are equal."""
    from pomdpjax.envs import mos

    m = pj.make("mos-5x5-2t-3o")
    n, c = 4000, m.num_cells
    k = jax.random.split(jax.random.key(0), 6)
    robot = mos.MosRobot(jnp.stack([jax.random.randint(k[0], (n,), 0, 2), jax.random.randint(k[1], (n,), 0, 2),
                                    jax.random.randint(k[2], (n,), 0, 4)], 1),
                         jax.random.bernoulli(k[3], 0.5, (n,)), jax.random.randint(k[4], (n,), 0, 3))
    cells = jax.random.randint(k[5], (n, 2), -1, 2)
    obs = ObjectObservation(robot, mos.MosObjectObs(cells, cells > 0))
    keys = np.asarray(jax.vmap(m.obs_key)(obs))
    raw = np.concatenate([np.asarray(robot.pose), np.asarray(robot.last_look)[:, None],
                          np.asarray(robot.finds)[:, None], np.asarray(cells), np.asarray(cells > 0)], 1)
    assert len({tuple(r) for r in keys}) == len({tuple(r) for r in raw}) > 100
