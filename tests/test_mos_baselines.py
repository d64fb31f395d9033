"""MOS baselines (greedy coverage, random) and pictures, on 5x5 worlds.

Independent truth: a plain-Python breadth-first search over poses for the greedy
tables; the model's own ``legal_actions`` and true state for legality and finds.
"""
from __future__ import annotations

import collections

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import pomdpjax as pj
from pomdpjax.beliefs.objects import ObjectHistograms
from pomdpjax.envs import mos
from pomdpjax.envs.mos import baselines, render

#: Neither target is in view from the start (robot at (0, 0) facing east).
WORLD = "r....\n.xx..\n.x..T\n...x.\nT...."
STEPS = 40


@pytest.fixture(scope="module")
def env():
    return mos.environment(mos.make_mos(WORLD, sigma=0.01, epsilon=0.99))


@pytest.fixture(scope="module")
def belief0(env):
    return ObjectHistograms.from_model(mos.agent(env))


@pytest.fixture(scope="module")
def greedy(env):
    return baselines.greedy_policy(env)


def _keys(*seeds):
    return jax.vmap(jax.random.key)(jnp.asarray(seeds, jnp.uint32))


@pytest.fixture(scope="module")
def greedy_eps(env, belief0, greedy):
    """Greedy episodes through ``jax.vmap(pj.run_episode)``: keys 0, 0, 1."""
    agent_model = mos.agent(env)
    run = jax.jit(jax.vmap(lambda k: pj.run_episode(k, env, agent_model, belief0, greedy, STEPS)))
    return run(_keys(0, 0, 1))


@pytest.fixture(scope="module")
def random_play(env, belief0):
    """Random-policy replays (keys 5, 6) and the same episodes by ``run_episode``."""
    policy = baselines.random_legal_policy()
    start = mos.true_state(env)
    played = jax.jit(jax.vmap(lambda k: render.replay(env, k, start, belief0, policy, 12)))
    ran = jax.jit(jax.vmap(lambda k: pj.run_episode(k, env, mos.agent(env), belief0, policy, 12)))
    return played(_keys(5, 6)), ran(_keys(5, 6))


def _robots(env, eps):
    """The robot before each step [B, T] (the start, then each observation's)."""
    start = mos.true_state(env).robot
    return jax.tree_util.tree_map(
        lambda s, o: jnp.concatenate([jnp.broadcast_to(s, (o.shape[0], 1) + s.shape), o[:, :-1]],
                                     axis=1), start, eps.observations.robot)


def _legal_taken(env, robots, actions, active) -> bool:
    """Every active step's action is legal, by the rules written out in numpy: a
    move onto a free cell of the grid, LOOK, or FIND right after a LOOK."""
    pose = np.asarray(robots.pose).reshape(-1, 3)
    last_look = np.asarray(robots.last_look).reshape(-1)
    acts = np.asarray(actions).reshape(-1)
    obst = np.asarray(env.obstacle_mask).reshape(env.length, env.width)
    dx, dy = np.array([0, 0, 1, -1, 0, 0]), np.array([-1, 1, 0, 0, 0, 0])
    x, y = pose[:, 0] + dx[acts], pose[:, 1] + dy[acts]
    inside = (x >= 0) & (x < env.width) & (y >= 0) & (y < env.length)
    free = inside & ~obst[np.clip(y, 0, env.length - 1), np.clip(x, 0, env.width - 1)]
    legal = np.where(acts < mos.LOOK, free, np.where(acts == mos.LOOK, True, last_look))
    return bool(legal[np.asarray(active).reshape(-1)].all())


@pytest.fixture(scope="module")
def on_beam(env):
    """bool[P, C]: cell on a beam from pose ``cell * 4 + direction`` (the model's
    ``view_mask``)."""
    p = np.arange(4 * env.num_cells)
    poses = jnp.asarray(np.stack([(p // 4) % env.width, (p // 4) // env.width, p % 4], 1),
                        jnp.int32)
    return np.asarray(jax.jit(jax.vmap(lambda q: env.view_mask(q, "on_beam")))(poses))


def _python_bfs(env, on_beam, goal: int) -> np.ndarray:
    """Moves from each pose (index cell * 4 + direction) to a pose with ``goal`` on
    a beam, by a breadth-first search backwards from those poses."""
    w, l = env.width, env.length
    obst = np.asarray(env.obstacle_mask)
    moves = [(0, -1, 3), (0, 1, 1), (1, 0, 0), (-1, 0, 2)]
    preds = collections.defaultdict(list)
    for cell in range(w * l):
        if obst[cell]:
            continue
        x, y = cell % w, cell // w
        for dx, dy, d2 in moves:
            nx, ny = x + dx, y + dy
            if 0 <= nx < w and 0 <= ny < l and not obst[ny * w + nx]:
                for d in range(4):
                    preds[(ny * w + nx) * 4 + d2].append(cell * 4 + d)
    dist = np.full(4 * w * l, baselines.UNREACHABLE)
    queue = collections.deque()
    for p in range(4 * w * l):
        if not obst[p // 4] and on_beam[p, goal]:
            dist[p] = 0
            queue.append(p)
    while queue:
        p = queue.popleft()
        for q in preds[p]:
            if dist[q] == baselines.UNREACHABLE:
                dist[q] = dist[p] + 1
                queue.append(q)
    return dist


@pytest.mark.parametrize("goal", [4, 14, 20, 7])  # a corner, a target, a target, an obstacle
def test_greedy_tables_match_a_python_bfs(env, on_beam, goal):
    tables = baselines.greedy_tables(env)
    want = _python_bfs(env, on_beam, goal)
    np.testing.assert_array_equal(np.asarray(tables.dist[goal]), want)
    # The first move leads one step closer.
    step = np.asarray(tables.step[goal])
    moves = {0: (0, -1, 3), 1: (0, 1, 1), 2: (1, 0, 0), 3: (-1, 0, 2)}
    for p in np.flatnonzero((want > 0) & (want < baselines.UNREACHABLE)):
        dx, dy, d = moves[int(step[p])]
        x, y = (p // 4) % 5 + dx, (p // 4) // 5 + dy
        assert want[(y * 5 + x) * 4 + d] == want[p] - 1


def _probs(env, cell_of: dict[int, int], found: tuple[int, ...] = ()) -> jnp.ndarray:
    """probs[n, 2C]: object i at ``cell_of[i]`` (found when listed), else uniform."""
    c = env.num_cells
    p = np.full((env.n_targets, 2 * c), 0.0, np.float32)
    for i in range(env.n_targets):
        if i in cell_of:
            p[i, cell_of[i] + (c if i in found else 0)] = 1.0
        else:
            p[i, :c] = 1.0 / c
    return jnp.asarray(p)


def test_greedy_action_rules(env):
    tables = baselines.greedy_tables(env)
    pose = jnp.array([0, 0, 0], jnp.int32)           # facing east along row 0
    in_view = _probs(env, {0: 3})                     # (3, 0): on a beam from the start
    decide = jax.jit(baselines.greedy_action)
    act = lambda probs, last: int(decide(tables, probs, pose, jnp.asarray(last)))  # noqa: E731
    assert act(in_view, False) == mos.LOOK
    assert act(in_view, True) == mos.FIND
    # Not sure enough after the LOOK: LOOK again (FIND with find_threshold = 0).
    unsure = in_view.at[0].set(in_view[0] * 0.9 + 0.1 / env.num_cells * (jnp.arange(50) < 25))
    assert act(unsure, True) == mos.LOOK
    assert int(decide(tables, unsure, pose, jnp.asarray(True), 1e-3, 0.0)) == mos.FIND
    # Target 1 sure at (0, 4), south: the first move of a shortest path (SOUTH).
    south = _probs(env, {1: 20})
    assert act(south, False) == mos.SOUTH
    # Object 0 already found: it is skipped for object 1.
    assert act(_probs(env, {0: 3, 1: 20}, found=(0,)), True) == mos.SOUTH
    # Everything found: LOOK (always legal).
    assert act(_probs(env, {0: 3, 1: 20}, found=(0, 1)), True) == mos.LOOK


def test_greedy_finds_every_target_with_legal_actions(env, greedy_eps):
    eps = greedy_eps
    found = np.asarray(eps.observations.objects.found).any(axis=1)       # [B, n]
    assert found.all(), found
    assert bool(eps.terminated.all()) and int(eps.steps.max()) < STEPS
    assert _legal_taken(env, _robots(env, eps), eps.actions, eps.active)
    # Each FIND found something new (+1000): no FIND was wasted.
    finds = (np.asarray(eps.actions) == mos.FIND) & np.asarray(eps.active)
    assert (np.asarray(eps.rewards)[finds] == 1000.0).all() and finds.sum(axis=1).min() >= 1
    assert int(eps.invalid_actions.sum()) == 0


def test_greedy_same_key_same_episode(greedy_eps):
    np.testing.assert_array_equal(greedy_eps.actions[0], greedy_eps.actions[1])
    np.testing.assert_array_equal(greedy_eps.discounted_return[0], greedy_eps.discounted_return[1])


def test_random_legal_policy_and_replay(env, belief0, random_play):
    played, ran = random_play
    np.testing.assert_array_equal(played.actions, ran.actions)         # replay == run_episode
    np.testing.assert_array_equal(played.rewards, ran.rewards)
    assert played.states.robot.pose.shape == (2, 13, 3)
    robots = jax.tree_util.tree_map(lambda x: x[:, :-1], played.states.robot)
    assert _legal_taken(env, robots, played.actions, played.active)
    act = np.asarray(ran.active)
    np.testing.assert_array_equal(np.asarray(played.states.robot.pose[:, 1:])[act],
                                  np.asarray(ran.observations.robot.pose)[act])
    # random_policy() masks with the belief's robot, stale without belief updates;
    # random_legal_policy keeps the belief as it was (update_belief=False).
    np.testing.assert_array_equal(played.beliefs.probs[:, -1], np.broadcast_to(
        belief0.probs, played.beliefs.probs[:, -1].shape))


def test_greedy_refuses_bad_input(env):
    with pytest.raises(TypeError, match="MosPOMDP"):
        baselines.greedy_policy(pj.make("tiger"))
    with pytest.raises(ValueError, match="tie_tol"):
        baselines.greedy_policy(env, tie_tol=1.5)
    with pytest.raises(ValueError, match="find_threshold"):
        baselines.greedy_policy(env, find_threshold=-0.1)
    other = mos.make_random_mos(4, 4, 1, 0)
    with pytest.raises(ValueError, match="4x4"):
        baselines.greedy_policy(other).init(jax.random.key(0), env,
                                            ObjectHistograms.from_model(env))


def _gids(ax) -> list[str]:
    return [a.get_gid() for a in ax.get_children() if a.get_gid()]


def test_draw_world_panels_overlay_and_bare(env, belief0):
    from matplotlib.figure import Figure

    state = mos.true_state(env)
    fig = render.draw_world(env, state, belief0)
    assert isinstance(fig, Figure) and len(fig.axes) == env.n_targets
    for ax in fig.axes:
        assert _gids(ax) == ["belief", "fov", "obstacles", "robot", "heading", "targets",
                             "found_targets"]
        assert ax.get_images()[0].get_array().shape == (env.length, env.width)
    over = render.draw_world(env, state, belief0.probs, layout="overlay")
    assert len(over.axes) == 1 and "belief" in _gids(over.axes[0])
    bare = render.draw_world(env, state)
    assert len(bare.axes) == 1 and "belief" not in _gids(bare.axes[0])
    fov = bare.axes[0].get_images()[0].get_array()[..., 3] > 0
    np.testing.assert_array_equal(fov, np.asarray(env.view_mask(state.robot.pose)).reshape(5, 5))


def test_draw_world_refuses_bad_input(env, belief0, random_play):
    played = jax.tree_util.tree_map(lambda x: x[0], random_play[0])
    with pytest.raises(ValueError, match="layout"):
        render.draw_world(env, mos.true_state(env), belief0, layout="grid")
    with pytest.raises(ValueError, match="one state"):
        render.draw_world(env, played.states)
    with pytest.raises(ValueError, match="probs of shape"):
        render.draw_world(env, mos.true_state(env), np.ones((2, 7)))


def test_draw_and_animate_episode(env, random_play):
    from matplotlib.animation import FuncAnimation

    played = jax.tree_util.tree_map(lambda x: x[0], random_play[0])
    figs = render.draw_episode(env, played.states, played.beliefs, steps=[0, 3],
                               actions=played.actions, rewards=played.rewards)
    assert len(figs) == 2 and all(len(f.axes) == env.n_targets for f in figs)
    assert figs[1]._suptitle.get_text().startswith("t = 3, after ")
    anim = render.animate_episode(env, played.states, played.beliefs, steps=range(3),
                                  layout="overlay")
    assert isinstance(anim, FuncAnimation) and len(list(anim.new_frame_seq())) == 3
    html = anim.to_jshtml()                          # renders every frame, on one figure
    assert html.count("data:image/png;base64") == 3
    with pytest.raises(ValueError, match="steps"):
        render.draw_episode(env, played.states, steps=[13])


def test_registry_baselines_need_a_mos_model():
    m = pj.make("mos-5x5-2t-3o")
    assert pj.make_solver("mos-greedy", m, {"find_threshold": 0.5}).name
    assert pj.make_solver("mos-random", m, {}).name
    with pytest.raises((TypeError, ValueError), match="MosPOMDP"):
        pj.make_solver("mos-greedy", pj.make("tiger"), {})
    with pytest.raises(ValueError, match="find_threshold"):
        pj.make_solver("mos-greedy", m, {"find_threshold": 2.0})
