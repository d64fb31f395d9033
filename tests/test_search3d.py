"""3D multi-object search (pomdpjax.envs.search3d): camera geometry against hand-made and
brute-force geometry, the factored belief against exact joint Bayes, episodes, errors."""
from __future__ import annotations

import dataclasses
import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import pomdpjax as pj
from pomdpjax.beliefs.objects import ObjectHistograms
from pomdpjax.envs import search3d as s3
from pomdpjax.envs.search3d import baselines, camera
from pomdpjax.models.objects import ObjectObservation, ObjectState
from pomdpjax.solvers.pouct import pouct

LOOK_PX, LOOK_NX, LOOK_PY, LOOK_NZ = 6, 7, 8, 11
MOVE_PX, MOVE_PY, MOVE_NZ = 0, 2, 5


def world(n, targets, robot, obstacles=(), direction=0):
    return s3.Search3DWorld(n, tuple(targets), robot, tuple(obstacles), direction)


view_fn = jax.jit(lambda m, r: m.view_mask(r))


def view_set(model, pos, d):
    mask = view_fn(model, s3.Search3DRobot(jnp.asarray(pos, jnp.int32), jnp.int32(d)))
    return {tuple(int(c) for c in np.asarray(camera.voxel_coords(v, model.n)))
            for v in np.flatnonzero(np.asarray(mask))}


# ----- camera ------------------------------------------------------------------------
def test_frustum_and_occlusion_hand_geometry():
    free = s3.search3d_model(world(5, [(4, 4, 4)], (0, 2, 2)), far=4.0)
    depth3 = {(3, y, z) for y in (1, 2, 3) for z in (1, 2, 3)}     # |lateral| < 3 tan 22.5 = 1.24
    assert view_set(free, (0, 2, 2), 0) == {(1, 2, 2), (2, 2, 2)} | depth3
    assert view_set(free, (0, 2, 2), 1) == set()                    # looking out of the world
    assert (4, 2, 2) not in view_set(free, (0, 2, 2), 0)            # depth 4: beyond the far plane
    assert (2, 3, 2) not in view_set(free, (0, 2, 2), 0)            # 45 deg off the axis: outside
    wall = s3.search3d_model(world(5, [(4, 4, 4)], (0, 2, 2), [(2, 2, 2)]), far=4.0)
    seen = view_set(wall, (0, 2, 2), 0)
    assert (3, 2, 2) not in seen                                    # right behind the obstacle
    assert seen == ({(1, 2, 2), (2, 2, 2)} | depth3) - {(3, 2, 2)}  # the rest passes beside it
    up = view_set(free, (2, 2, 0), 4)                               # looking +z
    assert (2, 2, 1) in up and (2, 2, 3) in up and (3, 3, 3) in up and (2, 2, 4) not in up


def test_grazing_a_corner_does_not_occlude():
    """The ray (0,0,0) -> (2,2,0) passes exactly through the corner between (1,0,0) and
    (0,1,0): those do not hide (2,2,0); (1,1,0), on the ray, does."""
    base = dict(fov=120.0, far=4.0)
    graze = s3.search3d_model(world(4, [(3, 3, 3)], (0, 0, 0), [(1, 0, 0), (0, 1, 0)]), **base)
    assert (2, 2, 0) in view_set(graze, (0, 0, 0), 0)
    block = s3.search3d_model(world(4, [(3, 3, 3)], (0, 0, 0), [(1, 1, 0)]), **base)
    assert (2, 2, 0) not in view_set(block, (0, 0, 0), 0)


def _pyramid_inside(p, d, fov, near, far):
    """Independent float64 frustum: mos3d-style planes from the corners of the near and
    far rectangles (camera at the origin), a point inside when behind all six.
    ``p``: one point [3] or many [m, 3] (NumPy, the planes built once)."""
    axis = camera.DIRECTIONS[d].astype(float)
    u, v = np.eye(3)[[i for i in range(3) if axis[i] == 0]]
    t = np.tan(np.radians(fov) / 2)
    corners = {(z, su, sv): z * (axis + t * (su * u + sv * v)) for z in (near, far)
               for su in (-1, 1) for sv in (-1, 1)}
    faces = [((near, 1, 1), (near, -1, 1), (near, 1, -1)), ((far, 1, 1), (far, 1, -1), (far, -1, 1))]
    for su, sv in ((1, 0), (-1, 0), (0, 1), (0, -1)):          # the four sides, through the apex
        a = corners[(far, su or 1, sv or 1)]
        b = corners[(far, su or -1, sv or -1)]
        faces.append((a, b, "apex"))
    centre = (near + far) / 2 * axis
    inside = np.ones(np.shape(p)[:-1], bool)
    for f in faces:
        if f[2] == "apex":
            a, b, c = f[0], f[1], np.zeros(3)
        else:
            a, b, c = (corners[k] for k in f)
        nrm = np.cross(b - a, c - a)
        nrm = nrm if np.dot(centre - a, nrm) < 0 else -nrm     # pointing out of the frustum
        inside &= (np.asarray(p, float) - a) @ nrm < 0
    return inside


def test_frustum_equals_an_independent_plane_test():
    offs = np.array(list(itertools.product(range(-4, 5), repeat=3)), np.int32)
    test = jax.jit(jax.vmap(camera.in_frustum, in_axes=(0, None, None, None, None)))
    for fov, near, far in ((45.0, 0.1, 3.5), (30.0, 1.5, 4.5), (150.0, 0.5, 2.5)):
        t = np.float32(np.tan(np.radians(fov) / 2))
        for d in range(6):
            got = np.asarray(test(jnp.asarray(offs), jnp.int32(d), t, jnp.float32(near), jnp.float32(far)))
            want = _pyramid_inside(offs, d, fov, near, far)          # [729]
            np.testing.assert_array_equal(got, want, err_msg=f"fov {fov} direction {d}")


def _slab_meets(o, c):
    """Independent float64 test: the open segment (0, o) meets the open cube at c."""
    lo, hi = 0.0, 1.0
    for oi, ci in zip(o, c):
        if oi == 0:
            if ci != 0:
                return False
            continue
        a, b = sorted(((ci - 0.5) / oi, (ci + 0.5) / oi))
        lo, hi = max(lo, a), min(hi, b)
    return lo < hi


def _slabs_meet(o, cs):
    """:func:`_slab_meets` for many cubes ``cs`` [m, 3] at once (NumPy, the same
    slab intervals): bool[m]."""
    cs = np.asarray(cs, float).reshape(-1, 3)
    lo, hi = np.zeros(len(cs)), np.ones(len(cs))
    ok = np.ones(len(cs), bool)
    for oi, ci in zip(o, cs.T):
        if oi == 0:
            ok &= ci == 0
            continue
        a, b = (ci - 0.5) / oi, (ci + 0.5) / oi
        lo, hi = np.maximum(lo, np.minimum(a, b)), np.minimum(hi, np.maximum(a, b))
    return ok & (lo < hi)


def test_occlusion_equals_brute_force():
    """``occluded`` (the march) equals a brute force over every voxel of random maps."""
    rng = np.random.default_rng(0)
    n = 6
    meets = jax.jit(jax.vmap(camera.segment_meets_voxel, in_axes=(None, 0)))
    occl = jax.jit(jax.vmap(lambda m, p, o: camera.occluded(m, n, n - 2, p, o),
                            in_axes=(None, None, 0)))
    cells = np.array(list(itertools.product(range(n), repeat=3)))  # (x, y, z)
    for trial in range(4):
        mask3 = rng.random((n, n, n)) < 0.2                         # [x, y, z]
        pos = rng.integers(0, n, 3)
        mask3[tuple(pos)] = False
        flat = np.zeros(n ** 3, bool)
        flat[np.asarray(camera.voxel_index(cells, n))] = mask3[tuple(cells.T)]
        offs = cells - pos
        got = np.asarray(occl(jnp.asarray(flat), jnp.asarray(pos, jnp.int32), jnp.asarray(offs, jnp.int32)))
        obst = cells[mask3[tuple(cells.T)]] - pos
        for o, g in zip(offs, got):
            others = obst[np.any(obst != o, axis=1)]
            want = bool(_slabs_meet(o, others).any())
            assert g == want, (trial, pos, o)
        o = offs[rng.integers(len(offs))]
        np.testing.assert_array_equal(np.asarray(meets(jnp.asarray(o), jnp.asarray(offs))),
                                      _slabs_meet(o, offs))


# ----- the model ---------------------------------------------------------------------
def test_transition_reward_and_observation_rules():
    m = s3.search3d_model(world(4, [(2, 1, 1), (0, 3, 3)], (0, 1, 1), [(0, 2, 1)]), far=3.0)
    env = s3.environment(m)
    s = env.init_state(jax.random.key(0))
    jstep = jax.jit(env.step)
    step = lambda st, a, k: jstep(jax.random.key(k), st, jnp.int32(a))  # noqa: E731
    out = step(s, MOVE_PY, 0)                                        # into the obstacle: no move
    assert list(np.asarray(out.next_state.robot.pos)) == [0, 1, 1] and float(out.reward) == -2.0
    assert list(np.asarray(out.observation.objects.voxel)) == [-1, -1]
    out = step(s, 12, 0)                                             # detect along +x: target 0
    assert float(out.reward) == 1000.0 and list(np.asarray(out.next_state.objects.found)) == [True, False]
    out2 = step(out.next_state, 12, 1)                               # nothing new
    assert float(out2.reward) == -1000.0
    out = step(s, LOOK_PX, 0)
    assert float(out.reward) == -1.0 and int(out.observation.objects.voxel[0]) == m.world.index((2, 1, 1))
    assert int(out.next_state.robot.direction) == 0 and int(out.observation.objects.voxel[1]) == -1
    done = ObjectState(s.robot, s3.Search3DObject(s.objects.voxel, jnp.array([True, True])))
    assert bool(m.is_terminal(done)) and float(m.reward(done, jnp.int32(12), done)) == 0.0
    assert list(np.asarray(m.legal_actions(s))) == [True, False, False, True, True, True] + [True] * 7


def test_observation_sampling_matches_log_prob():
    m = s3.search3d_model(world(4, [(2, 1, 1)], (0, 1, 1)), far=3.0, alpha=3.0, beta=1.0)
    obj = s3.Search3DObject(jnp.int32(m.world.index((2, 1, 1))), jnp.asarray(False))
    robot = s3.Search3DRobot(jnp.array([0, 1, 1], jnp.int32), jnp.int32(0))
    zs = jax.jit(jax.vmap(m.observe_object, in_axes=(0, None, None, None)))(
        jax.random.split(jax.random.key(0), 4000), obj, robot, jnp.int32(LOOK_PX))
    log_prob = jax.jit(m.object_obs_log_prob)
    assert abs(float(jnp.mean(zs.voxel == obj.voxel)) - 0.75) < 0.03
    def lp(v, a, r=robot):
        z = s3.Search3DObjectObs(jnp.int32(v), jnp.asarray(False))
        return float(log_prob(z, obj, r, jnp.int32(a)))

    assert np.isclose(np.exp(lp(-1, LOOK_PX)), 0.25) and np.isclose(np.exp(lp(int(obj.voxel), LOOK_PX)), 0.75)
    assert lp(int(obj.voxel) + 1, LOOK_PX) == -np.inf and lp(-1, MOVE_PX) == 0.0
    back = s3.Search3DRobot(robot.pos, jnp.int32(1))
    assert lp(-1, LOOK_NX, back) == 0.0 and lp(int(obj.voxel), LOOK_NX, back) == -np.inf  # out of view


def test_factored_belief_equals_joint_bayes_n3_k2():
    """n = 3, k = 2, one obstacle: the factored histogram after looks, moves and detects
    equals exact Bayes over the 54 x 54 enumerated joint object states."""
    m = s3.search3d_model(world(3, [(2, 1, 1), (2, 1, 2)], (0, 1, 1), [(1, 1, 2)]),
                          far=3.0, fov=100.0, alpha=4.0, beta=1.0)
    env = s3.environment(m)
    states = m.enumerate_object_states()
    v = int(states.voxel.shape[0])
    pairs = np.array(list(itertools.product(range(v), range(v))))
    joint = jax.tree_util.tree_map(lambda x: jnp.stack([x[pairs[:, 0]], x[pairs[:, 1]]], 1), states)
    log_joint = np.asarray(jax.jit(jax.vmap(lambda o: m.init_log_prob(
        ObjectState(m.init_robot(), o))))(joint), np.float64)

    @jax.jit
    def successors(robot, a):
        nxt = jax.vmap(lambda o: m.transition(jax.random.key(0), ObjectState(robot, o), a))(joint)
        idx = jax.vmap(jax.vmap(m.object_index))(nxt.objects)
        return idx[:, 0] * v + idx[:, 1]

    likelihood = jax.jit(lambda obs, a: jax.vmap(
        lambda o: m.obs_log_prob(obs, ObjectState(obs.robot, o), a))(joint))
    update = jax.jit(lambda b, a, o: b.update(None, m, a, o))
    step = jax.jit(env.step)
    belief, state = ObjectHistograms.from_model(m), env.init_state(jax.random.key(0))
    for t, a in enumerate([LOOK_PX, 12, MOVE_PY, LOOK_PX, LOOK_NZ, 6 + 4, 12, LOOK_NX]):
        a = jnp.int32(a)
        out = step(jax.random.key(10 + t), state, a)
        moved = np.full(len(pairs), -np.inf)
        np.logaddexp.at(moved, np.asarray(successors(belief.robot, a)), log_joint)
        post = moved + np.asarray(likelihood(out.observation, a), np.float64)
        log_joint = post - np.logaddexp.reduce(post)
        belief, state = update(belief, a, out.observation), out.next_state
    np.testing.assert_allclose(np.outer(belief.probs[0], belief.probs[1]),
                               np.exp(log_joint).reshape(v, v), atol=1e-5)
    assert bool(state.objects.found[0])                               # the first Detect found it
    assert np.isclose(float(jnp.sum(belief.probs[0, v // 2:])), 1.0)


def test_obs_keys_are_exact():
    m = pj.make("search3d-4n-2k")
    k = jax.random.split(jax.random.key(0), 4)
    n = 3000
    robot = s3.Search3DRobot(jax.random.randint(k[0], (n, 3), 0, 2), jax.random.randint(k[1], (n,), 0, 6))
    vox = jax.random.randint(k[2], (n, 2), -1, 2)
    found = jax.random.bernoulli(k[3], 0.5, (n, 2))
    keys = np.asarray(jax.jit(jax.vmap(m.obs_key))(
        ObjectObservation(robot, s3.Search3DObjectObs(vox, found))))
    raw = np.concatenate([np.asarray(robot.pos), np.asarray(robot.direction)[:, None], np.asarray(vox),
                          np.asarray(found)], 1)
    assert keys.shape == (n, 3) and len({tuple(r) for r in keys}) == len({tuple(r) for r in raw}) > 100


# ----- episodes, planners, registry ----------------------------------------------------
def test_same_key_same_episode_and_batch_equals_loop():
    env = pj.make("search3d-4n-2k", seed=1)
    b0 = pj.make_belief("search3d-4n-2k", jax.random.key(0), env)
    planner = pj.make_solver("search3d-random", env)
    run = jax.jit(lambda k: pj.run_episode(k, env, s3.agent(env), b0, planner, 30))
    keys = jax.random.split(jax.random.key(3), 3)
    batch = jax.jit(jax.vmap(run))(keys)
    for i in range(3):
        one = run(keys[i])
        np.testing.assert_array_equal(np.asarray(one.actions), np.asarray(batch.actions[i]))
        np.testing.assert_array_equal(np.asarray(one.rewards), np.asarray(batch.rewards[i]))
    again = run(keys[0])
    np.testing.assert_array_equal(np.asarray(again.actions), np.asarray(batch.actions[0]))


def test_greedy_finds_every_target():
    """Greedy coverage on a 4^3 world with the near-perfect default sensor: both found."""
    env = pj.make("search3d-4n-2k", seed=1)
    b0 = pj.make_belief("search3d-4n-2k", jax.random.key(0), env)
    planner = pj.make_solver("search3d-greedy", env)
    ep = jax.jit(lambda k: pj.run_episode(k, env, s3.agent(env), b0, planner, 70))(jax.random.key(0))
    assert bool(ep.terminated) and int(np.sum(np.asarray(ep.rewards) == 1000.0)) >= 1
    assert float(np.sum(np.asarray(ep.rewards) == -1000.0)) == 0 and int(ep.steps) < 70


def test_greedy_gives_up_an_enclosed_voxel():
    """The centre of a 3^3 world walled in on all six sides can never be seen: the
    greedy policy marks it unreachable and still finds the target."""
    walls = [(1, 1, 0), (1, 1, 2), (1, 0, 1), (1, 2, 1), (0, 1, 1), (2, 1, 1)]
    m = s3.search3d_model(world(3, [(2, 2, 2)], (0, 0, 0), walls), far=3.0)
    env, b0 = s3.environment(m), ObjectHistograms.from_model(m)
    planner = baselines.greedy_policy(m)
    ep = jax.jit(lambda k: pj.run_episode(k, env, m, b0, planner, 60))(jax.random.key(0))
    assert bool(ep.terminated) and 1000.0 in np.asarray(ep.rewards).tolist()
    centre = m.world.index((1, 1, 1))
    probs = jnp.zeros((1, 54)).at[0, centre].set(1.0)                 # all belief on the centre
    act = jax.jit(baselines.greedy_action, static_argnums=4)
    a, (goal, banned) = act(m, probs, m.init_robot(), (jnp.int32(-1), jnp.zeros(27, bool)), 2)
    assert int(a) == 6 and int(goal) == -1 and np.flatnonzero(np.asarray(banned)).tolist() == [centre]


def test_greedy_tables_give_the_same_action():
    """``greedy_action`` with :func:`greedy_tables` equals it without, on random
    beliefs and poses of a walled world (an enclosed voxel, obstacles in the way)."""
    walls = [(1, 1, 0), (1, 1, 2), (1, 0, 1), (1, 2, 1), (0, 1, 1), (2, 1, 1), (3, 3, 3)]
    m = s3.search3d_model(world(4, [(2, 2, 2), (0, 3, 0)], (0, 0, 0), walls), far=3.0)
    c = m.num_voxels
    tables = jax.jit(baselines.greedy_tables, static_argnums=1)(m, 3)
    free = np.flatnonzero(~np.asarray(m.obstacle_mask))
    rng = np.random.default_rng(0)
    n_cases = 40
    probs = rng.random((n_cases, 2, 2 * c)).astype(np.float32) ** 8      # peaked beliefs
    probs[:, :, c:] *= rng.random((n_cases, 2, 1)) < 0.3                  # some targets found
    probs /= probs.sum(-1, keepdims=True)
    pos = np.asarray(camera.voxel_coords(jnp.asarray(rng.choice(free, n_cases)), 4), np.int32)
    robots = s3.model.Search3DRobot(jnp.asarray(pos), jnp.asarray(rng.integers(0, 6, n_cases), jnp.int32))
    start = (jnp.int32(-1), jnp.zeros((c,), bool))
    act = jax.jit(jax.vmap(lambda p, r, t: baselines.greedy_action(m, p, r, start, 3, tables=t)[0],
                           in_axes=(0, 0, None)))
    with_tables = np.asarray(act(jnp.asarray(probs), robots, tables))
    without = np.asarray(act(jnp.asarray(probs), robots, None))
    np.testing.assert_array_equal(with_tables, without)
    assert len(set(with_tables.tolist())) >= 4                            # moves, looks, detects
    assert np.asarray(tables.dist).shape == (c, c) and np.asarray(tables.dirs).dtype == np.uint8
    centre = m.world.index((1, 1, 1))
    assert int(tables.dist[centre].min()) == c + 1                       # no reachable view


def test_pouct_finds_an_object_on_a_tiny_world():
    """PO-UCT (200 simulations, depth 10, c = 1000) on 3^3 voxels, the target out of the
    first view: a failed Detect rules the view out, the next ones find it."""
    m = s3.search3d_model(world(3, [(0, 2, 2)], (0, 1, 1)), far=3.0, fov=100.0)
    env = s3.environment(m)
    b0 = ObjectHistograms.from_model(m)
    planner = pouct(num_sims=200, max_depth=10, exploration_const=1000.0)
    ep = jax.jit(lambda k: pj.run_episode(k, env, m, b0, planner, 10))(jax.random.key(0))
    assert bool(ep.terminated) and 1000.0 in np.asarray(ep.rewards).tolist()


def test_registry_names_and_settings():
    assert float(pj.make("search3d-4n-2k").far) == 3.0
    assert float(pj.make("search3d-8n-3k").far) == 4.0 and float(pj.make("search3d-16n-1k").far) == 7.0
    m = pj.make("search3d-5n-2k", far=2.5, seed=4, num_obstacles=6, alpha=10.0)
    assert float(m.far) == 2.5 and float(m.alpha) == 10.0 and len(m.world.obstacles) == 6
    assert m.prior == "world" and pj.make_belief("search3d-5n-2k", jax.random.key(0), m).probs.shape == (2, 250)
    assert m.world == s3.random_world(5, 2, 6, 4)
    assert (s3.default_far(5), s3.default_far(6), s3.default_far(12), s3.default_far(32)) == (3.0, 3.0, 4.0, 7.0)
    assert {"search3d-random", "search3d-greedy", "search3d-pouct"} <= set(pj.list_solvers())
    p = pj.make_solver("search3d-pouct", m, {"num_sims": 8})
    assert p.name == "pouct-coverage"


@pytest.mark.parametrize("build, message", [
    (lambda: world(4, [(1, 1, 1)], (0, 0, 0), [(1, 1, 1)]), r"targets\[0\] at \(1, 1, 1\) is inside an obstacle"),
    (lambda: world(4, [(4, 0, 0)], (0, 0, 0)), r"targets\[0\] at \(4, 0, 0\) is outside the 4x4x4 world"),
    (lambda: world(4, [(1, 0, 0), (1, 0, 0)], (0, 0, 0)), r"targets\[0\] and targets\[1\] share"),
    (lambda: world(0, [(0, 0, 0)], (0, 0, 0)), "n must be an int >= 1"),
    (lambda: world(4, [(1, 0, 0)], (0, 0, 0), [(0, 0, 0)]), "robot at .* is inside an obstacle"),
    (lambda: s3.make_search3d(4, 1, far=0.0), "far must be a finite number > 0"),
    (lambda: s3.make_search3d(4, 1, far=-1.0), "far must be"),
    (lambda: s3.make_search3d(4, 1, fov=180.0), r"fov must be in \(0, 180\)"),
    (lambda: s3.make_search3d(4, 1, fov=0.0), r"fov must be in \(0, 180\)"),
    (lambda: s3.make_search3d(4, 1, alpha=0.0), "alpha must be"),
    (lambda: s3.make_search3d(4, 1, beta=-1.0), "beta must be"),
    (lambda: s3.make_search3d(0, 1), "n must be an int >= 1"),
    (lambda: s3.make_search3d(2, 8), "do not fit"),
])
def test_construction_errors(build, message):
    with pytest.raises(ValueError, match=message):
        build()


def test_smart_rollout_detects_only_what_is_in_view():
    # Target 0 at (2, 1, 1) is in view along +x from (0, 1, 1); target 1 is not.
    m = s3.search3d_model(world(4, [(2, 1, 1), (0, 3, 3)], (0, 1, 1), [(0, 2, 1)]), far=3.0)
    s = s3.true_state(m)
    policy = jax.jit(jax.vmap(baselines.smart_rollout(m), in_axes=(0, None)))
    keys = jax.random.split(jax.random.key(0), 64)
    assert (np.asarray(policy(keys, s)) == s3.DETECT).all()
    found0 = ObjectState(s.robot, s3.Search3DObject(s.objects.voxel, jnp.array([True, False])))
    acts = np.asarray(policy(keys, found0))                 # nothing unfound in view
    legal = np.asarray(m.legal_actions(found0))
    assert (acts != s3.DETECT).all() and legal[acts].all()
    assert len(set(acts.tolist())) > 5                      # spread over the moves and looks
    agent, rollout = baselines.knowledge(s3.environment(m))
    assert agent.prior == "uniform" and callable(rollout)
    with pytest.raises(TypeError, match="Search3DPOMDP"):
        baselines.smart_rollout(pj.make("tiger"))


# ----- the heuristic leaf values and the coverage planner ------------------------------
from pomdpjax.envs.search3d import heuristic  # noqa: E402


def test_view_moves_equals_brute_force_over_poses():
    """view_moves is the Manhattan distance to the nearest pose that has the voxel in its
    frustum (no obstacles: frustum = view), per direction; n ** 3 where none exists."""
    n = 4
    m = s3.search3d_model(world(n, [(3, 3, 3)], (0, 0, 0)), far=3.0)
    poses = np.array(list(itertools.product(range(n), repeat=3)), np.int32)
    vis = jax.jit(jax.vmap(m.visible, in_axes=(0, None, None)))
    moves = jax.jit(jax.vmap(lambda p, v: heuristic.view_moves(m, p, v), in_axes=(0, None)))
    for v in (0, 21, 42, 63):
        got = np.asarray(moves(jnp.asarray(poses[::5]), jnp.int32(v)))          # [P, 6]
        assert got.shape == (len(poses[::5]), 6) and got.dtype == np.int32
        for d in range(6):
            ok = np.asarray(vis(jnp.asarray(poses), jnp.int32(d), jnp.int32(v)))
            for row, p in zip(got, poses[::5]):
                dist = np.abs(poses - p).sum(1)
                assert row[d] == (dist[ok].min() if ok.any() else n ** 3)


def test_look_moves_table_honours_view_blocked():
    """Without view_blocked each row is look_moves; with it, a voxel hidden from every
    pose but one is valued at the Manhattan distance to that pose plus one LOOK."""
    n, c = 3, 27
    m = s3.search3d_model(world(n, [(2, 2, 2)], (0, 0, 0)), far=3.0)
    table = jax.jit(heuristic.look_moves_table)          # the model is an argument
    plain = np.asarray(table(m))
    coords = np.array([[v % n, v // n % n, v // (n * n)] for v in range(c)], np.int32)
    moves = jax.jit(heuristic.look_moves)                  # one program for the 27 rows
    want = np.stack([np.asarray(moves(m, jnp.asarray(p))) for p in coords])
    np.testing.assert_array_equal(plain, want)
    clear = dataclasses.replace(m, view_blocked=jnp.zeros((c, c), bool))
    np.testing.assert_array_equal(np.asarray(table(clear)), want)
    target, only = m.world.index((1, 1, 2)), m.world.index((1, 1, 0))   # seen from below only
    blocked = np.ones((c, c), bool)
    blocked[:, :] = False
    blocked[:, target] = True
    blocked[only, target] = False
    got = np.asarray(table(dataclasses.replace(m, view_blocked=jnp.asarray(blocked))))
    np.testing.assert_array_equal(got[:, target], np.abs(coords - coords[only]).sum(1) + 1)
    others = np.arange(c) != target
    np.testing.assert_array_equal(got[:, others], want[:, others])


def test_heuristic_value_hand_case_and_distance():
    """Target 0 two voxels ahead of the camera: with look_first one LOOK then DETECT,
    find_reward * gamma - look_cost; without it, find_reward now. Further away: less."""
    m = s3.search3d_model(world(4, [(2, 1, 1)], (0, 1, 1)), far=3.0)
    value = jax.jit(lambda s: heuristic.heuristic_value(m, s))
    s = s3.true_state(m)
    np.testing.assert_allclose(float(value(s)), 1000.0 * 0.99 - 1.0, rtol=1e-6)
    now = jax.jit(lambda s: heuristic.heuristic_value(m, s, look_first=False))(s)
    np.testing.assert_allclose(float(now), 1000.0, rtol=1e-6)
    vals = [float(value(ObjectState(s3.Search3DRobot(jnp.array([0, 1, z], jnp.int32), jnp.int32(0)),
                                    s.objects))) for z in (1, 2, 3)]       # 0, 1, 2 moves off
    assert vals[0] > vals[1] > vals[2]
    far_away = s3.Search3DRobot(jnp.array([3, 3, 3], jnp.int32), jnp.int32(1))
    assert float(value(ObjectState(far_away, s.objects))) < float(value(s))
    found = ObjectState(s.robot, s3.Search3DObject(s.objects.voxel, jnp.array([True])))
    assert float(value(found)) == 0.0
    short = jax.jit(lambda s, t: heuristic.heuristic_value(m, s, t, horizon="steps_left"))(
        s, jnp.int32(1))
    assert float(short) == 0.0                 # the detection (step 1) is past a 1-step horizon
    batch = jax.vmap(value)(jax.tree_util.tree_map(lambda x: jnp.stack([x, x]), s))
    assert batch.shape == (2,)


def test_coverage_value_one_voxel_belief_and_distance():
    """A known target's value is find_reward * gamma ** (moves + look); a searched one's
    is below it (the schedule's rank) and falls as the robot moves away; viewing voxels
    (ruling them out) makes the rest sooner."""
    m = s3.search3d_model(world(4, [(3, 1, 1)], (0, 1, 1)), far=3.0)
    v = m.world.index((3, 1, 1))
    marg = jnp.zeros((1, 64)).at[0, v].set(1.0)
    s = s3.true_state(m)
    none = jnp.zeros((64,), bool)
    # every call below is jitted (one program each): eagerly, the per-voxel vmaps
    # would dispatch, and compile, op by op
    known = jax.jit(lambda s, viewed: heuristic.coverage_value(
        m, marg, s, viewed, known=jnp.array([True])))(s, none)
    np.testing.assert_allclose(float(known), 1000.0 * 0.99 ** 2, rtol=1e-5)   # 1 move + look
    f = jax.jit(lambda s, viewed: heuristic.coverage_value(m, marg, s, viewed))
    assert float(f(s, none)) < float(known)
    assert np.asarray(jax.jit(heuristic.look_moves)(m, s.robot.pos))[v] == 2
    vals = [float(f(ObjectState(s3.Search3DRobot(jnp.array([x, 3, 3], jnp.int32), jnp.int32(0)),
                                s.objects), none)) for x in (3, 2, 1, 0)]
    assert all(a > b for a, b in zip(vals, vals[1:]))                  # further: smaller
    uniform = jnp.ones((1, 64))
    g = jax.jit(lambda s, viewed: heuristic.coverage_value(m, uniform, s, viewed))
    seen = view_fn(m, s.robot)
    assert float(g(s, seen)) > float(g(s, none))       # fewer voxels left to cover: sooner
    table = jax.jit(heuristic.view_table)(m)
    tracked = heuristic.ViewTracking(m, table)
    out = jax.jit(tracked.step)(jax.random.key(0), tracked.wrap(s), jnp.int32(LOOK_PX))
    np.testing.assert_array_equal(np.asarray(out.next_state.viewed), np.asarray(seen))
    assert np.asarray(table).shape == (6 * 64, 64)


def test_coverage_pouct_never_undoes_the_last_move():
    """With ``no_reversal`` (the default) the root action is the best other visited
    action when the search's own choice is the reverse of the last move; a LOOK
    clears the ban."""
    m = s3.search3d_model(world(4, [(3, 3, 3), (0, 3, 0)], (1, 1, 1)), far=3.0)
    b0 = ObjectHistograms.from_model(m)
    free = heuristic.coverage_pouct(num_sims=50, no_reversal=False)
    banned = heuristic.coverage_pouct(num_sims=50)
    key = jax.random.key(3)
    inner = free.init(key, m, b0)
    a, _, info = jax.jit(lambda k, s: free.plan(k, m, b0, s))(key, inner)
    a = int(a)
    tree = info["tree"]
    q, n, legal = (np.asarray(x[0]) for x in (tree.q_values, tree.action_visits, tree.legal))
    ok = legal & (n > 0)
    ok[a] = False
    want = int(np.argmax(np.where(ok, q, -np.inf)))
    got, (_, ban), _ = jax.jit(lambda k, s: banned.plan(k, m, b0, s))(key, (inner, jnp.int32(a)))
    assert int(got) == want != a and int(ban) == a
    state = banned.init(key, m, b0)
    assert int(state[1]) == -1
    obs = m.step(key, s3.true_state(m), jnp.int32(2)).observation
    _, after_move = banned.update(key, m, b0, state, jnp.int32(2), obs)   # +y: -y is banned
    _, after_look = banned.update(key, m, b0, after_move, jnp.int32(LOOK_PX), obs)
    assert int(after_move[1]) == 3 and int(after_look[1]) == -1


def test_coverage_pouct_finds_both_targets_and_errors():
    m = s3.search3d_model(world(3, [(0, 2, 2), (2, 0, 0)], (1, 1, 1)), far=3.0)
    env, b0 = s3.environment(m), ObjectHistograms.from_model(m)
    planner = heuristic.coverage_pouct(num_sims=100)
    ep = jax.jit(lambda k: pj.run_episode(k, env, m, b0, planner, 40))(jax.random.key(0))
    assert bool(ep.terminated) and float(np.sum(np.asarray(ep.rewards) == -1000.0)) == 0
    with pytest.raises(ValueError, match="rate must be > 0"):
        heuristic.coverage_pouct(rate=0.0)
    with pytest.raises(ValueError, match="rollout_policy"):
        heuristic.coverage_pouct(rollout_policy=lambda k, s: 0)
    with pytest.raises(ValueError, match="horizon must be"):
        heuristic.heuristic_leaf(horizon="forever")
    state = planner.init(jax.random.key(0), m, b0)      # (its tables, the kept tree)
    with pytest.raises(TypeError, match="belief must be an ObjectHistograms"):
        planner.plan(jax.random.key(0), m, b0.probs, state)
    with pytest.raises(TypeError, match="model must be a Search3DPOMDP"):
        planner.plan(jax.random.key(0), pj.make("tiger"), b0, state)
    with pytest.raises(TypeError, match="model must be a Search3DPOMDP"):
        planner.init(jax.random.key(0), pj.make("tiger"), b0)
