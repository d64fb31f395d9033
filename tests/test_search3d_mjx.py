"""The MJX 3D search environment: scene, physics, visibility, episodes.

Skipped when ``mujoco.mjx`` cannot be imported (the ``mjx`` extra). Compiled
functions are shared through module fixtures: compile time dominates.
"""
from __future__ import annotations

import math

import numpy as np
import pytest

mjx = pytest.importorskip("mujoco.mjx", reason="mujoco-mjx is not installed (pip install -e '.[mjx]')")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from pomdpjax.envs.search3d_mjx import physics, scene  # noqa: E402

V = 0.5   # voxel of the test scenes, metres


@pytest.fixture(scope="module")
def wall_scene():
    """A 2 m room with one wall box across the line y = 0.25 at x = 1."""
    spec = scene.SceneSpec(room=2.0, voxel=V, num_targets=1,
                           furniture=(scene.Box("wall", (1.0, 0.25, 0.75), (0.05, 0.2, 0.2)),))
    mj = scene.build_model(spec)
    return mj, mjx.put_model(mj)


def _data(m, qpos, target=(0.25, 1.75, 1.75)):
    d = mjx.make_data(m)
    d = d.replace(qpos=jnp.asarray(qpos, jnp.float32),
                  mocap_pos=jnp.asarray(target, jnp.float32).reshape(1, 3))
    return physics.refresh(m, d)


@pytest.fixture(scope="module")
def seen_fn(wall_scene):
    """jit of ``visible`` from a qpos, a target position, points, far, own ids."""
    _, m = wall_scene

    @jax.jit
    def f(qpos, target, points, far, ids):
        return physics.visible(m, _data(m, qpos, target), points, far, ids)
    return f


def test_frustum_and_occlusion_against_hand_geometry(wall_scene, seen_fn):
    mj, _ = wall_scene
    gid = mj.geom("target0").id
    q = [0.25, 0.25, 0.0, 0.75, 0.0, 0.0]       # camera at (0.25, 0.25, 0.75) looking +x
    pts = jnp.asarray([[1.75, 0.25, 0.75],      # straight ahead, behind the wall
                       [1.75, 0.75, 0.75],      # 18.4 deg left of the axis, line clears the wall
                       [1.25, 1.25, 0.75],      # 45 deg left: outside the 22.5 deg half-angle
                       [1.25, 0.25, 1.75],      # 45 deg up: outside
                       [0.05, 0.25, 0.75]],     # behind the camera
                      jnp.float32)
    far_target = jnp.asarray([1.0, 1.75, 1.75])    # the target out of the way
    none = jnp.full((5,), -1, jnp.int32)
    # every call below has the same shapes (five points), so seen_fn compiles once
    got = np.asarray(seen_fn(jnp.asarray(q), far_target, pts, 3.0, none))
    np.testing.assert_array_equal(got, [False, True, False, False, False])
    # the far plane: depth 1.5 is seen with far 2, not with far 1.4
    got = np.asarray(seen_fn(jnp.asarray(q), far_target, pts, 1.4, none))
    assert not got[1]
    # a target box around the point: seen as its own geom, hidden when not named
    tgt = jnp.asarray([1.75, 0.75, 0.75])
    own = np.asarray(seen_fn(jnp.asarray(q), tgt, pts, 3.0, none.at[1].set(gid)))
    anon = np.asarray(seen_fn(jnp.asarray(q), tgt, pts, 3.0, none))
    assert own[1] and not anon[1]
    # turn the camera to +y (pan pi/2): the point at 45 deg now lies 45 deg right: out;
    # one straight along +y is in
    q2 = [0.25, 0.25, 0.0, 0.75, math.pi / 2, 0.0]
    pts2 = pts.at[:2].set(jnp.asarray([[1.25, 1.25, 0.75], [0.25, 1.75, 0.75]]))
    got = np.asarray(seen_fn(jnp.asarray(q2), far_target, pts2, 3.0, none))
    np.testing.assert_array_equal(got[:2], [False, True])


def test_in_frustum_matches_angles():
    rng = np.random.default_rng(0)
    pts = rng.uniform(-3, 3, size=(400, 3)).astype(np.float32)
    rot = np.eye(3, dtype=np.float32)               # looks along -z
    got = np.asarray(physics.in_frustum(jnp.zeros(3), jnp.asarray(rot), jnp.asarray(pts), 2.0))
    depth = -pts[:, 2]
    t = math.tan(math.radians(22.5))
    want = ((depth >= 0.1) & (depth <= 2.0) & (np.abs(pts[:, 0]) <= t * depth)
            & (np.abs(pts[:, 1]) <= t * depth))
    np.testing.assert_array_equal(got, want)


# ----- the environment ---------------------------------------------------------------
from pomdpjax.beliefs.objects import ObjectHistograms  # noqa: E402
from pomdpjax.envs import search3d  # noqa: E402
from pomdpjax.envs.search3d.baselines import random_legal_policy  # noqa: E402
from pomdpjax.envs.search3d_mjx import env as menv  # noqa: E402
from pomdpjax.simulate import make_batch_runner, run_episode  # noqa: E402

#: The batch size this file runs (and docs/search3d_mjx.md advertises).
BATCH = 1024
STEPS = 3


@pytest.fixture(scope="module")
def env():
    return menv.make_search3d_mjx("small", seed=0, targets=((0, 0, 1), (2, 0, 2)),
                                  robot=(0, 2, 1), direction=3)


@pytest.fixture(scope="module")
def step_fn(env):
    return jax.jit(env.step)


@pytest.fixture(scope="module")
def pose_fn(env):
    """jit: camera (position, rotation) of a state's qpos."""
    m = env.scene.m

    @jax.jit
    def f(qpos):
        d = physics.refresh(m, mjx.make_data(m).replace(qpos=qpos))
        return physics.camera_pose(m, d, env.scene.camera)
    return f


POSE_TOL_M = 2e-3        # metres, after the default 25 substeps
POSE_TOL_RAD = 5e-3


def test_torso_and_tilt_actions_reach_the_commanded_pose(env, step_fn, pose_fn):
    s = env.init_state(jax.random.key(0))
    pos0 = np.asarray(s.robot.pos)
    # torso up one voxel (MOVE_PZ = 4), then look up (LOOK_PZ = 10), then look along +x
    out = step_fn(jax.random.key(1), s, jnp.int32(4))
    p, rot = pose_fn(out.next_state.robot.qpos)
    want = (pos0 + [0, 0, 1] + 0.5) * V
    np.testing.assert_allclose(np.asarray(p), want, atol=POSE_TOL_M)
    np.testing.assert_array_equal(np.asarray(out.observation.robot.pos), pos0 + [0, 0, 1])
    out = step_fn(jax.random.key(2), out.next_state, jnp.int32(10))
    p, rot = pose_fn(out.next_state.robot.qpos)
    np.testing.assert_allclose(-np.asarray(rot)[:, 2], [0, 0, 1], atol=POSE_TOL_RAD)
    np.testing.assert_allclose(np.asarray(p), want, atol=POSE_TOL_M)
    assert int(out.observation.robot.direction) == 4
    out = step_fn(jax.random.key(3), out.next_state, jnp.int32(6))
    _, rot = pose_fn(out.next_state.robot.qpos)
    np.testing.assert_allclose(-np.asarray(rot)[:, 2], [1, 0, 0], atol=POSE_TOL_RAD)


def test_observation_format_and_look_detects_a_visible_target(env, step_fn):
    ab = menv.agent(env)
    assert isinstance(ab, search3d.Search3DPOMDP) and ab.prior == "uniform"
    # the robot at (0, 2, 1) looks along -y (direction 3): target 0 at (0, 0, 1) is in view
    s = env.init_state(jax.random.key(0))
    assert bool(s.robot.seen[0]) and not bool(s.robot.seen[1])
    out = step_fn(jax.random.key(0), s, jnp.int32(6 + 3))
    o = out.observation
    assert isinstance(o.robot, search3d.Search3DRobot)
    assert isinstance(o.objects, search3d.Search3DObjectObs)
    assert o.objects.voxel.dtype == jnp.int32 and o.objects.found.dtype == jnp.bool_
    np.testing.assert_array_equal(np.asarray(o.objects.voxel), [16, -1])   # (0,0,1): (1*4+0)*4+0
    ref = jax.eval_shape(lambda k: ab.observe(k, ab.init_state(k), jnp.int32(9)), jax.random.key(0))
    got = jax.eval_shape(lambda: o)
    assert jax.tree_util.tree_structure(ref) == jax.tree_util.tree_structure(got)
    # detect finds it (+1000), and the agent's likelihood of the observation is finite
    out2 = step_fn(jax.random.key(1), out.next_state, jnp.int32(search3d.DETECT))
    assert float(out2.reward) == 1000.0
    np.testing.assert_array_equal(np.asarray(out2.next_state.objects.found), [True, False])
    lp = ab.obs_log_prob(o, search3d.environment(ab).true_state()._replace(
        robot=o.robot), jnp.int32(9))
    assert np.isfinite(float(lp))


@pytest.fixture(scope="module")
def episodes(env):
    """The single-episode function and the batch runner (random legal actions)."""
    ab = menv.agent(env)
    b0 = ObjectHistograms.from_model(ab)
    planner = random_legal_policy()
    single = jax.jit(lambda k: run_episode(k, env, ab, b0, planner, STEPS))
    batch = make_batch_runner(env, ab, b0, planner, STEPS, devices=jax.local_devices()[:1],
                              per_step=True)
    return single, batch


def test_same_key_same_episode_and_batch_equals_loop(env, episodes):
    single, batch = episodes
    key = jax.random.key(7)
    e0 = single(jax.random.fold_in(key, 0))
    e0b = single(jax.random.fold_in(key, 0))
    jax.tree_util.tree_map(np.testing.assert_array_equal, e0, e0b)
    # the pose MJX reached, rounded, is the abstract model's prediction at every step
    ab = search3d.environment(menv.agent(env))
    r = ab.init_robot()
    for t in range(STEPS):
        r = ab.robot_transition(None, r, e0.actions[t])
        np.testing.assert_array_equal(np.asarray(e0.observations.robot.pos[t]), np.asarray(r.pos))
        assert int(e0.observations.robot.direction[t]) == int(r.direction)
    keys = jax.vmap(lambda i: jax.random.fold_in(key, i))(jnp.arange(BATCH, dtype=jnp.uint32))
    eb = jax.block_until_ready(batch(keys))                # the advertised batch size runs
    assert eb.actions.shape == (BATCH, STEPS)
    for i in (0, 1, BATCH - 1):
        ei = single(jax.random.fold_in(key, i))
        np.testing.assert_array_equal(np.asarray(eb.actions[i]), np.asarray(ei.actions))
        np.testing.assert_array_equal(np.asarray(eb.rewards[i]), np.asarray(ei.rewards))
        assert float(eb.discounted_return[i]) == float(ei.discounted_return)
    assert len({tuple(np.asarray(a)) for a in eb.actions[:16]}) > 1   # episodes differ


def test_construction_errors():
    with pytest.raises(ValueError, match="does not divide"):
        scene.check_spec(scene.SceneSpec(room=2.0, voxel=0.3))
    with pytest.raises(ValueError, match="far"):
        menv.make_search3d_mjx("small", far=0.0)
    xml = scene.scene_xml(scene.small_scene())
    with pytest.raises(ValueError, match="no joint 'tilt'"):
        menv.make_search3d_mjx("small", mjcf=xml.replace('name="tilt" type="hinge"', 'name="tlt" type="hinge"')
                               .replace('joint="tilt"', 'joint="tlt"'))
    with pytest.raises(ValueError, match="no camera 'eye'"):
        menv.make_search3d_mjx("small", mjcf=xml.replace('camera name="eye"', 'camera name="cam"'))
    with pytest.raises(ValueError, match="inside an obstacle"):
        menv.make_search3d_mjx("small", targets=((3, 3, 0), (0, 0, 0)))   # the cabinet's voxel


def test_scene_sizes_and_obstacle_voxels():
    small = menv.make_search3d_mjx("small", seed=0)
    large = menv.make_search3d_mjx("large", seed=0)
    assert (small.abstract.n, large.abstract.n) == (4, 8)
    assert small.abstract.world.obstacles == ((3, 3, 0),)                  # the cabinet
    assert set(large.abstract.world.obstacles) == {(7, 0, 0), (0, 7, 0)}
    assert large.scene.mj.nmat >= 1 and large.scene.mj.nmocap == large.abstract.n_targets
    assert small.far_m == pytest.approx((7 - 0.5) * V)                      # far = 7 voxels


def test_registry_names_give_the_physics_world_and_the_voxel_agent():
    """``search3d-mjx-small``: the environment runs MJX; ``make_agent`` gives the
    abstract voxel model the command line plans on; the default belief is the
    agent's uniform prior, from either model. Without an agent hook the agent
    plans on the environment's own model."""
    import pomdpjax as pj
    from pomdpjax.envs import search3d, search3d_mjx

    env = pj.make("search3d-mjx-small", seed=1)
    assert isinstance(env, search3d_mjx.MjxSearch3D)
    agent = pj.envs.make_agent("search3d-mjx-small", env)
    assert isinstance(agent, search3d.Search3DPOMDP) and agent.prior == "uniform"
    assert agent.n == 4 and agent.num_actions == env.num_actions
    for m in (env, agent):
        probs = np.asarray(pj.make_belief("search3d-mjx-small", jax.random.key(0), m).probs)
        assert probs.shape == (agent.n_targets, 2 * 4 ** 3)
        np.testing.assert_allclose(probs.sum(axis=1), 1.0, atol=1e-6)
    tiger = pj.make("tiger")
    assert pj.envs.make_agent("tiger", tiger) is tiger


def test_occlusion_agent_sees_what_the_camera_sees(env):
    """``agent(env, occlusion=True)``: the scene's thin furniture occludes in the
    agent's model too. Over every pose (64 voxels x 6 directions) its view test of
    the two targets equals the camera's (``seen``); the obstacle-voxel model
    differs where the table top hides a target."""
    n, c = env.abstract.n, env.abstract.num_voxels
    plain, occ = menv.agent(env, occlusion=False), menv.agent(env)
    assert plain.view_blocked is None and occ.view_blocked.shape == (c, c)
    poses = jnp.arange(6 * c, dtype=jnp.int32)
    pos, d = search3d.camera.voxel_coords(poses // 6, n), poses % 6
    voxels = env.abstract.target_voxels

    @jax.jit
    def seen(p, di):
        q = menv.joint_targets(p, di, env.scene.voxel)
        r = menv.MjxRobot(p, di, jnp.zeros((env.scene.mj.nq,)).at[:6].set(q),
                          jnp.zeros((env.scene.mj.nv,)), jnp.zeros((2,), bool))
        return env._observe_pose(env.data(r, voxels), voxels)[2]

    want = np.asarray(jax.jit(jax.vmap(seen))(pos, d))                     # [384, 2]
    # one jitted program per model structure (the models are arguments): view(occ)
    # and view(plain) compile once each instead of dispatching op by op
    in_view = jax.jit(lambda m, p, di: jax.vmap(lambda p, di: m.in_view(
        search3d.Search3DRobot(p, di), voxels))(p, di))
    view = lambda m: np.asarray(in_view(m, pos, d))                        # noqa: E731
    np.testing.assert_array_equal(view(occ), want)
    # target 1 at (2, 0, 2) above the table: from (2, 0, 0) looking +z the top hides it
    row = (2 * 6 + 4)                                                      # voxel (2, 0, 0), +z
    assert view(plain)[row, 1] and not want[row, 1]
    # the table top hides the voxels under it from above and those above it from below;
    # under it, the line between its legs is clear
    blocked = menv.scene_view_blocked(env.scene.mj, n, env.scene.voxel)
    idx = lambda x, y, z: (z * n + y) * n + x                              # noqa: E731
    assert blocked[idx(2, 0, 1), idx(2, 0, 0)] and blocked[idx(3, 1, 2), idx(3, 1, 0)]
    assert blocked[idx(3, 0, 0), idx(3, 0, 2)] and not blocked[idx(0, 0, 0), idx(2, 0, 0)]
    assert not blocked[idx(0, 1, 1), idx(0, 3, 1)]                          # the shelf's front
    assert not blocked[np.arange(c), np.arange(c)].any()


def test_view_blocked_replaces_the_obstacle_march_and_is_checked(env):
    world = search3d.Search3DWorld(4, ((3, 0, 0),), (0, 0, 0), ((1, 0, 0),))
    m = search3d.search3d_model(world)
    robot = search3d.Search3DRobot(jnp.asarray([0, 0, 0], jnp.int32), jnp.int32(0))
    # jitted with the model as an argument: m2 and m3 share one program
    in_view = jax.jit(lambda m, v: m.in_view(robot, v))
    assert not bool(in_view(m, jnp.int32(2)))                           # behind the obstacle
    none = jnp.zeros((64, 64), bool)
    m2 = menv.dataclasses.replace(m, view_blocked=none)
    assert bool(in_view(m2, jnp.int32(2)))                              # the table rules
    m3 = menv.dataclasses.replace(m, view_blocked=none.at[0, 1].set(True))
    assert not bool(in_view(m3, jnp.int32(1))) and bool(in_view(m3, jnp.int32(2)))
    with pytest.raises(ValueError, match="view_blocked"):
        menv.dataclasses.replace(m, view_blocked=jnp.zeros((64, 63), bool))
    with pytest.raises(ValueError, match="view_blocked must be a bool"):
        menv.dataclasses.replace(m, view_blocked=jnp.zeros((64, 64), jnp.int32))
    with pytest.raises(TypeError, match="occlusion"):
        menv.agent(env, occlusion=1)
