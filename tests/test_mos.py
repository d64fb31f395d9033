"""pomdp-py's 2D multi-object search (pomdpjax.envs.mos): worlds, sensors, model."""
from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import pomdpjax as pj
from pomdpjax.envs import mos
from pomdpjax.envs.mos import EAST, FIND, LOOK, NORTH, NULL, SOUTH, WEST
from pomdpjax.models.objects import ObjectObservation, ObjectState

# pomdp-py's random_world(10, 10, 3, 10) after random.seed(seed), seeds 0..4, printed by
# pomdp-py 1.3's example_worlds.random_world in its own virtual environment.
POMDP_PY_RANDOM_WORLDS = {
    0: "..........\n....T.....\n....x...xT\n.........x\nx.....x...\n.T.....x..\n......x...\n"
       "........x.\n....x..r..\n.x........",
    1: "T....Tr.T.\n.........x\n..........\n....x.x...\n.x........\n..........\nx.........\n"
       "xx.....x..\n..........\n..x...x...",
    2: "....T.....\nx.........\n..........\n..........\n..x.......\nTx.....T..\n..x...r...\n"
       "..........\n.....xxx..\nx..xx.....",
    3: "..........\nr.........\n...T..T.x.\n...x......\n..........\n..........\n........T.\n"
       "x.......x.\n....x..x..\n.x.x.x.x..",
    4: "..........\n.xx.......\n.......x..\nx...T.....\nT.Tx.x..x.\n....r.....\nxx........\n"
       "..........\n........x.\n..........",
}

# pomdp-py's MosEnvironment.state_transition on these worlds (its random_world(8, 8, 3, 12)
# after random.seed(0), (1) and (5)), one step per action digit (0 N, 1 S, 2 E, 3 W,
# 4 Look, 5 Find); per step the robot's x y direction, the found targets as a bit mask, the reward.
POMDP_PY_TRAJECTORIES = [
    ("....T.r.\nT.x.x..x\n....x...\n.....x..\nx.x.....\n.x......\n.....xxx\n....x..T",
     "laser fov=90 min_range=1 max_range=4 angle_increment=0.5 occlusion_enabled=False",
     "255254511154034343223445355452",
     "7 0 0 0 -2;7 0 0 0 -1000;7 0 0 0 -1000;7 0 0 0 -2;7 0 0 0 -1000;7 0 0 0 -1;7 0 0 0 -1000;"
     "7 0 0 0 -2;7 0 0 0 -2;7 0 0 0 -2;7 0 0 0 -1000;7 0 0 0 -1;7 0 0 0 -2;6 0 2 0 -2;6 0 2 0 -1;"
     "5 0 2 0 -2;5 0 2 0 -1;4 0 2 0 -2;5 0 0 0 -2;6 0 0 0 -2;5 0 2 0 -2;5 0 2 0 -1;5 0 2 0 -1;"
     "5 0 2 1 1000;4 0 2 1 -2;4 0 2 1 -1000;4 0 2 1 -1000;4 0 2 1 -1;4 0 2 1 -1000;5 0 0 1 -2"),
    ("x.....Tx\n..xxx...\n........\n....xrxT\n........\n.x......\n......xx\nx..T...x",
     "laser fov=120 min_range=1 max_range=3 angle_increment=5 occlusion_enabled=False",
     "345033453451",
     "5 3 0 0 -2;5 3 0 0 -1;5 3 0 2 1000;5 2 3 2 -2;4 2 2 2 -2;3 2 2 2 -2;3 2 2 2 -1;"
     "3 2 2 2 -1000;2 2 2 2 -2;2 2 2 2 -1;2 2 2 2 -1000;2 3 1 2 -2"),
    ("T..x....\n..x.....\n..x.....\nxxTT....\n......x.\nr...x...\n..xx....\nx.x..x..",
     "proximity radius=2 occlusion_enabled=False",
     "410444242215",
     "0 5 0 0 -1;0 6 1 0 -2;0 5 3 0 -2;0 5 3 0 -1;0 5 3 0 -1;0 5 3 0 -1;1 5 0 0 -2;1 5 0 0 -1;"
     "2 5 0 0 -2;3 5 0 0 -2;3 5 0 0 -2;3 5 0 4 -1000"),
]

FAN_5X5 = ".....\n.....\n..r..\n.....\nT...."


def cells(world_width: int, *xy: tuple[int, int]) -> set[int]:
    return {y * world_width + x for x, y in xy}


def mask_cells(mask) -> set[int]:
    return set(np.flatnonzero(np.asarray(mask)).tolist())


def pose(x, y, d):
    return jnp.asarray([x, y, d], jnp.int32)


# jitted with the model as an argument: models with the same static settings share a compilation
step_fn = jax.jit(lambda m, k, s, a: m.step(k, s, a))
transition_fn = jax.jit(lambda m, k, s, a: m.transition(k, s, a))
obs_log_probs_fn = jax.jit(lambda m, zs, obj, robot, a: jax.vmap(
    m.object_obs_log_prob, in_axes=(0, None, None, None))(zs, obj, robot, a))
view_fn = jax.jit(lambda m, p, region="in_range": m.view_mask(p, region), static_argnums=2)
trans_lp_fn = jax.jit(lambda m, s1, s, a: m.transition_log_prob(s1, s, a))
obs_lp_fn = jax.jit(lambda m, o, s1, a: m.obs_log_prob(o, s1, a))
sample_obs_fn = jax.jit(lambda m, keys, obj, robot, a: jax.vmap(
    m.observe_object, in_axes=(0, None, None, None))(keys, obj, robot, a))


# ----- worlds ------------------------------------------------------------------------
@pytest.mark.parametrize("seed", sorted(POMDP_PY_RANDOM_WORLDS))
def test_random_world_matches_pomdp_py(seed):
    assert mos.random_world(10, 10, 3, 10, seed) == POMDP_PY_RANDOM_WORLDS[seed]


def test_parse_world_orders_targets_in_reading_order():
    w = mos.parse_world("\n  rx.B \n.A.x\n")
    assert (w.width, w.length, w.robot) == (4, 2, (0, 0))
    assert w.obstacles == ((1, 0), (3, 1)) and w.targets == ((3, 0), (1, 1))
    assert w.target_names == ("B", "A") and w.sensor is None
    assert mos.parse_world(mos.world_text(w)) == w
    w2 = mos.parse_world("r.T\n***\nr: proximity radius=2 occlusion_enabled=False")
    assert w2.sensor == "proximity radius=2 occlusion_enabled=False"


def test_example_worlds():
    w = mos.world_from_name("world1")
    assert (w.width, w.length, w.num_targets, len(w.obstacles)) == (7, 7, 2, 10)
    assert mos.world_from_name("world3").num_targets == 3


@pytest.mark.parametrize("text, message", [
    ("r.?\n..T", "line 1, column 3: unknown character '?'"),
    ("r..\n..T.", "line 2: row of width 4, expected 3"),
    ("...\n..T", "no robot"),
    ("r..\n.qT", "line 2, column 2: a second robot 'q'"),
    ("r..\n.x.", "no target"),
    ("r.T\n***\nq: laser fov=90", "sensor for unknown robot 'q'"),
])
def test_bad_world_strings(text, message):
    with pytest.raises(ValueError, match=message.replace("?", r"\?")):
        mos.parse_world(text)


@pytest.mark.parametrize("kwargs, message", [
    (dict(obstacles=((1, 1),), targets=((1, 1),)), r"target 0 at \(1, 1\) shares its cell with obstacle 0"),
    (dict(obstacles=(), targets=((3, 0),)), r"target 0 at \(3, 0\) is off the 3x2 grid"),
    (dict(obstacles=(), targets=((0, 0),)), "shares its cell with robot"),
    (dict(obstacles=(), targets=()), "at least one"),
])
def test_bad_world_placements(kwargs, message):
    with pytest.raises(ValueError, match=message):
        mos.World(3, 2, robot=(0, 0), **kwargs)


def test_random_world_rejects_overfull_grid():
    with pytest.raises(ValueError, match="do not fit"):
        mos.random_world(2, 2, 2, 2, 0)


# ----- sensors -----------------------------------------------------------------------
def test_parse_sensor():
    s = mos.parse_sensor("laser fov=120 min_range=0.5 max_range=3 angle_increment=2 occlusion_enabled=True")
    assert (s.fov, s.min_range, s.max_range, s.angle_increment, s.occlusion) == (120, 0.5, 3, 2, True)
    p = mos.parse_sensor("proximity radius=3 occlusion_enabled=False")
    assert (p.fov, p.min_range, p.max_range, p.angle_increment) == (360, 0.1, 3, 0.25)


@pytest.mark.parametrize("text, message", [
    ("laser fov=0", r"fov must be in \(0, 360\]"),
    ("laser fov=400", r"fov must be in \(0, 360\]"),
    ("laser max_range=0", "max_range must be > 0"),
    ("laser min_range=-1", "min_range must be >= 0"),
    ("laser min_range=3 max_range=2", "min_range .* must be <= max_range"),
    ("laser angle_increment=0", "angle_increment must be > 0"),
    ("proximity radius=0", "radius must be > 0"),
    ("laser fov=90 colour=red", "unknown laser setting 'colour'"),
    ("proximity fov=90", "unknown proximity setting 'fov'"),
    ("sonar fov=90", "unknown sensor type 'sonar'"),
    ("laser fov", "expected key=value"),
    ("laser fov=wide", "fov must be a number"),
    ("laser occlusion_enabled=maybe", "occlusion_enabled must be True or False"),
])
def test_bad_sensor_strings(text, message):
    with pytest.raises(ValueError, match=message):
        mos.parse_sensor(text)


def _model(sensor, world=FAN_5X5, **kw):
    return mos.make_mos(world, sensor=sensor, **kw)


def test_fan_hand_computed():
    """Robot at (2, 2) of a 5x5 grid, range 1-2, fov 90: within 45 degrees of the heading."""
    m = _model("laser fov=90 min_range=1 max_range=2 angle_increment=0.5")
    east = cells(5, (3, 2), (4, 2), (3, 1), (3, 3))
    north = cells(5, (2, 1), (2, 0), (1, 1), (3, 1))
    west = cells(5, (1, 2), (0, 2), (1, 1), (1, 3))
    for region in ("in_range", "on_beam"):
        assert mask_cells(view_fn(m, pose(2, 2, 0), region)) == east
        assert mask_cells(view_fn(m, pose(2, 2, 3), region)) == north
        assert mask_cells(view_fn(m, pose(2, 2, 2), region)) == west
    # a 45-degree increment leaves one beam each side: bearings 0.00 and 5.50 (-45 deg)
    gaps = _model("laser fov=90 min_range=1 max_range=2 angle_increment=45")
    assert mask_cells(view_fn(gaps, pose(2, 2, 0), "in_range")) == east
    assert mask_cells(view_fn(gaps, pose(2, 2, 0), "on_beam")) == cells(5, (3, 2), (4, 2), (3, 1))


def test_fan_with_occlusion_hides_cells_behind_an_obstacle():
    world = ".....\n.....\n..rx.\n.....\nT...."
    fan = "laser fov=90 min_range=1 max_range=2 angle_increment=0.5 occlusion_enabled={}"
    open_ = _model(fan.format(False), world)
    occ = _model(fan.format(True), world)
    assert mask_cells(view_fn(open_, pose(2, 2, 0))) == cells(5, (3, 2), (4, 2), (3, 1), (3, 3))
    for region in ("in_range", "on_beam"):
        assert mask_cells(view_fn(occ, pose(2, 2, 0), region)) == cells(5, (3, 2), (3, 1), (3, 3))


def test_proximity_region():
    m = _model("proximity radius=1")
    assert mask_cells(view_fn(m, pose(2, 2, 1))) == cells(5, (1, 2), (3, 2), (2, 1), (2, 3))


def test_fan_sizes_match_pomdp_py():
    """Cells over the 4 directions, counted with pomdp-py's within_range / valid_beam."""
    for text, n_in, n_beam in (("laser fov=90 min_range=1 max_range=5 angle_increment=5", 92, 48),
                               ("laser fov=120 min_range=0 max_range=3 angle_increment=10", 37, 13),
                               ("laser fov=90 min_range=1 max_range=4 angle_increment=0.5", 56, 56)):
        fan = mos.build_fan(mos.parse_sensor(text))
        assert int(np.sum(np.asarray(fan.in_range))) == n_in
        assert int(np.sum(np.asarray(fan.on_beam))) == n_beam


# ----- model -------------------------------------------------------------------------
def test_find_after_look_rewards():
    m = _model("laser fov=90 min_range=1 max_range=2 angle_increment=0.5", ".....\n..r.T\n.....")
    step = lambda k, s, a: step_fn(m, k, s, a)  # noqa: E731
    s = m.true_state()
    assert int(s.objects.cell[0]) == 1 * 5 + 4
    s1 = step(jax.random.key(0), s, jnp.int32(LOOK))
    assert float(s1.reward) == -1.0 and bool(s1.next_state.robot.last_look)
    s2 = step(jax.random.key(1), s1.next_state, jnp.int32(FIND))
    assert float(s2.reward) == 1000.0 and bool(s2.next_state.objects.found[0]) and bool(s2.done)
    # once every target is found nothing pays
    assert float(m.reward(s2.next_state, jnp.int32(EAST), s2.next_state)) == 0.0
    # facing west, the target is out of view: Find after Look finds nothing
    west = step(jax.random.key(2), s, jnp.int32(WEST)).next_state
    look = step(jax.random.key(3), west, jnp.int32(LOOK)).next_state
    miss = step(jax.random.key(4), look, jnp.int32(FIND))
    assert float(miss.reward) == -1000.0 and not bool(miss.next_state.objects.found[0])


def test_find_without_look_marks_but_costs():
    """pomdp-py marks targets in view on any Find; without a Look first it pays -1000."""
    m = _model("laser fov=90 min_range=1 max_range=2 angle_increment=0.5", "..r.T\n.....",
               stop_after_finds=False)
    s = m.true_state()
    st = step_fn(m, jax.random.key(0), s, jnp.int32(FIND))
    assert float(st.reward) == -1000.0 and bool(st.next_state.objects.found[0])
    assert not bool(m.legal_actions(s)[FIND])


def test_moves_blocked_by_obstacles_and_edges():
    m = _model("laser", "rx.\n...\n..T")
    s = m.true_state()
    for a in (EAST, NORTH, WEST):
        nxt = transition_fn(m, jax.random.key(0), s, jnp.int32(a))
        np.testing.assert_array_equal(nxt.robot.pose, [0, 0, 0])
    down = transition_fn(m, jax.random.key(0), s, jnp.int32(SOUTH))
    np.testing.assert_array_equal(down.robot.pose, [0, 1, 1])
    np.testing.assert_array_equal(m.legal_actions(s), [False, True, False, False, True, False])
    assert float(m.reward(s, jnp.int32(EAST), s)) == -2.0


def test_pomdp_py_trajectories_replay():
    for world, sensor, actions, expected in POMDP_PY_TRAJECTORIES:
        m = mos.make_mos(world, sensor=sensor, stop_after_finds=False)
        s = m.true_state()
        for t, (a, row) in enumerate(zip(actions, expected.split(";"))):
            x, y, d, found, r = map(int, row.split())
            out = step_fn(m, jax.random.key(t), s, jnp.int32(int(a)))
            s = out.next_state
            bits = sum(1 << i for i, f in enumerate(np.asarray(s.objects.found)) if f)
            assert (list(map(int, s.robot.pose)), bits, float(out.reward)) == ([x, y, d], found, r), t


def test_stop_rule_and_terminal():
    m = _model("laser", "r...\n...T\nT...")
    s = m.true_state()
    for k in range(2):
        assert not bool(m.is_terminal(s))
        s = transition_fn(m, jax.random.key(k), s, jnp.int32(FIND))
    assert int(s.robot.finds) == 2 and bool(m.is_terminal(s))
    assert not bool(_model("laser", "r...\n...T\nT...", stop_after_finds=False).is_terminal(s))


def _all_outcome_probs(m, obj, robot, action):
    zs = mos.MosObjectObs(jnp.arange(-1, m.num_cells, dtype=jnp.int32),
                          jnp.full((m.num_cells + 1,), bool(obj.found)))
    lp = obs_log_probs_fn(m, zs, obj, robot, action)
    return np.exp(np.asarray(lp, np.float64))


@pytest.mark.parametrize("target", [(3, 1), (0, 2)])     # in view, out of view
def test_observation_sampling_matches_log_prob(target):
    m = _model("laser fov=90 min_range=1 max_range=3 angle_increment=0.5", "r....\n.....\n...T.",
               sigma=0.7, epsilon=0.8)
    obj = mos.MosObject(jnp.int32(target[1] * 5 + target[0]), jnp.asarray(False))
    robot = mos.MosRobot(pose(1, 1, 0), jnp.asarray(True), jnp.int32(0))
    p = _all_outcome_probs(m, obj, robot, jnp.int32(LOOK))
    assert abs(p.sum() - 1.0) < 1e-5
    n = 40_000
    keys = jax.random.split(jax.random.key(5), n)
    z = sample_obs_fn(m, keys, obj, robot, jnp.int32(LOOK))
    freq = np.bincount(np.asarray(z.cell) + 1, minlength=m.num_cells + 1) / n
    assert np.max(np.abs(freq - p)) < 4.5 * np.sqrt(0.25 / n)
    assert not np.any(np.asarray(z.found))
    # any other action: nothing observed, with certainty
    q = _all_outcome_probs(m, obj, robot, jnp.int32(EAST))
    assert q[0] == 1.0 and q[1:].sum() == 0.0
    other = sample_obs_fn(m, keys, obj, robot, jnp.int32(FIND))
    assert np.all(np.asarray(other.cell) == NULL)


def test_observation_in_view_is_mostly_the_true_cell():
    m = mos.make_mos("world1")               # the benchmark's sigma 0.05, epsilon 0.95
    obj = mos.MosObject(jnp.int32(3), jnp.asarray(False))        # (3, 0), in the robot's fan
    robot = mos.MosRobot(pose(0, 0, 0), jnp.asarray(True), jnp.int32(0))
    p = _all_outcome_probs(m, obj, robot, jnp.int32(LOOK))
    assert abs(p[1 + 3] - (0.95 + 0.025 / 49)) < 1e-5 and abs(p[0] - 0.025) < 1e-6
    wrong_found = mos.MosObjectObs(jnp.int32(3), jnp.asarray(True))
    assert float(m.object_obs_log_prob(wrong_found, obj, robot, jnp.int32(LOOK))) == -np.inf


def test_enumeration_prior_and_likelihood_helpers():
    m = mos.make_mos("world0")
    states = m.enumerate_object_states()
    assert states.cell.shape == (2 * m.num_cells,) and m.deterministic_objects
    np.testing.assert_array_equal(jax.jit(jax.vmap(m.object_index))(states), np.arange(2 * m.num_cells))
    s0 = jax.jit(m.init_state)(jax.random.key(0))
    assert s0.objects.cell.shape == (1,) and not bool(s0.objects.found[0])
    assert abs(float(jax.jit(m.init_log_prob)(s0)) + np.log(m.num_cells)) < 1e-5
    s = m.true_state()
    s1 = transition_fn(m, jax.random.key(1), s, jnp.int32(SOUTH))
    assert float(trans_lp_fn(m, s1, s, jnp.int32(SOUTH))) == 0.0
    assert float(trans_lp_fn(m, s, s, jnp.int32(SOUTH))) == -np.inf
    o = step_fn(m, jax.random.key(2), s, jnp.int32(SOUTH)).observation
    assert float(obs_lp_fn(m, o, s1, jnp.int32(SOUTH))) == 0.0
    assert m.obs_key(o).dtype == jnp.int32 and m.obs_key(o).shape == (1 + 1,)   # robot, one target


def test_jit_vmap_and_determinism():
    m = pj.make("mos-10x10-3t-10o")
    n = 16
    keys = jax.random.split(jax.random.key(0), n)
    states = jax.jit(jax.vmap(m.init_state))(keys)
    actions = jnp.arange(n, dtype=jnp.int32) % m.num_actions
    batched = jax.jit(jax.vmap(m.step))(keys, states, actions)
    assert batched.reward.shape == (n,) and batched.next_state.objects.cell.shape == (n, 3)
    assert batched.observation.objects.cell.shape == (n, 3)
    one = jax.tree_util.tree_map(lambda x: x[5], states)
    single = step_fn(m, keys[5], one, actions[5])
    chex.assert_trees_all_equal(single, jax.tree_util.tree_map(lambda x: x[5], batched))
    chex.assert_trees_all_equal(single, step_fn(m, keys[5], one, actions[5]))
    masks = jax.jit(jax.vmap(m.legal_actions))(states)
    assert masks.shape == (n, 6) and not np.any(np.asarray(masks[:, FIND]))


def test_registry_names_and_settings():
    m = pj.make("mos-10x10-3t-10o", seed=2, epsilon=0.9)
    assert mos.world_text(m.world) == POMDP_PY_RANDOM_WORLDS[2] and float(m.epsilon) == np.float32(0.9)
    assert pj.make("mos-world1").world == mos.world_from_name("world1")
    assert isinstance(pj.make("mos-world0").true_state(), ObjectState)
    assert ObjectObservation is not None


@pytest.mark.parametrize("kwargs, message", [
    (dict(epsilon=1.5), r"epsilon must be in \[0, 1\]"),
    (dict(epsilon=-0.1), r"epsilon must be in \[0, 1\]"),
    (dict(sigma=-1.0), "sigma must be >= 0"),
    (dict(discount=1.5), r"discount must be in \(0, 1\]"),
    (dict(world="world9"), "unknown example world 'world9'"),
    (dict(world="r.T\n.%."), "line 2, column 2: unknown character '%'"),
])
def test_bad_model_settings(kwargs, message):
    with pytest.raises(ValueError, match=message):
        mos.make_mos(**kwargs)
