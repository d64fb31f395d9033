"""The POMCPOW paper's problems: Laser Tag, Simple Light Dark, Sub Hunt, VDP Tag.

Truth used: the DESPOT C++ ``lasertag`` observation probabilities that LaserTag.jl's
``test/emulate_cpp_lasertag.jl`` records; hand-computed transitions and rewards
from the original packages' definitions; numerical integration; SciPy's normal
densities and ODE solver; empirical frequencies of the samplers.
"""
from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import integrate, stats

import pomdpjax as pj
from pomdpjax import envs
from pomdpjax.beliefs import Particles
from pomdpjax.envs.lasertag import LaserTagState, make_lasertag
from pomdpjax.envs.simple_lightdark import make_simple_lightdark
from pomdpjax.envs.subhunt import SubState, beam_index, make_subhunt
from pomdpjax.envs.vdptag import VDPTagState, make_vdptag

I = lambda *v: jnp.asarray(v, jnp.int32)  # noqa: E731
F = lambda *v: jnp.asarray(v, jnp.float32)  # noqa: E731


N = 8000  # draws per empirical check (one compiled shape per sampler)


def _keys(n=N, seed=0):
    return jax.random.split(jax.random.key(seed), n)


class _Fns:
    """A model's functions compiled once: single calls and ``N``-key samplers."""

    def __init__(self, m):
        self.m = m
        self.trans = jax.jit(m.transition)
        self.reward = jax.jit(m.reward)
        self.lp = jax.jit(m.obs_log_prob)
        self.term = jax.jit(m.is_terminal)
        self.trans_n = jax.jit(jax.vmap(m.transition, (0, None, None)))
        self.obs_n = jax.jit(jax.vmap(m.observe, (0, None, None)))
        self.init_n = jax.jit(jax.vmap(m.init_state))


@pytest.fixture(scope="module")
def lt():
    return _Fns(make_lasertag())


@pytest.fixture(scope="module")
def sld():
    return _Fns(make_simple_lightdark())


@pytest.fixture(scope="module")
def sub():
    return _Fns(make_subhunt())


@pytest.fixture(scope="module")
def vdp():
    return _Fns(make_vdptag())


# ----------------------------------------------------------------------------------
# Laser Tag
# ----------------------------------------------------------------------------------
# LaserTag.jl test/emulate_cpp_lasertag.jl: the map of `./lasertag -r 7`, Julia (x, y)
# 1-based, robot positions, readings and the C++ probabilities. The C++ frame has y
# growing south, so (col, row) = (x - 1, 7 - y) maps the readings onto N, E, S, W,
# NE, SE, SW, NW here.
_CPP_OBSTACLES = [(1, 1), (5, 1), (2, 2), (6, 2), (10, 3), (6, 4), (10, 4), (3, 7)]
_CPP_CASES = [
    ((1, 6), (4, 9, 0, 0, 6, 2, 0, 0), 0.00258604), ((2, 6), (1, 8, 0, 0, 2, 0, 1, 1), 0.000232729),
    ((3, 6), (5, 8, 0, 0, 7, 1, 1, 0), 0.000177984), ((4, 6), (4, 7, 0, 0, 0, 1, 0, 3), 0.000319759),
    ((5, 6), (2, 3, 0, 2, 4, 0, 0, 5), 1.58596e-05), ((6, 6), (0, 3, 1, 3, 2, 0, 2, 5), 1.2223e-05),
    ((7, 6), (4, 4, 0, 6, 4, 2, 0, 6), 3.82869e-05), ((7, 5), (4, 2, 0, 6, 4, 4, 2, 0), 3.78645e-05),
    ((7, 4), (2, 2, 3, 0, 3, 4, 3, 4), 0.000100641), ((7, 3), (1, 2, 4, 4, 2, 6, 0, 0), 0.000288588),
    ((8, 3), (1, 1, 2, 5, 2, 4, 6, 1), 1.19013e-05), ((8, 2), (1, 2, 4, 0, 0, 0, 1, 2), 0.00023327),
    ((9, 2), (0, 2, 4, 0, 1, 0, 6, 2), 0.000348013), ((10, 2), (0, 0, 0, 1, 0, 1, 4, 0), 0.000925637),
    ((10, 1), (0, 0, 1, 2, 1, 0, 9, 0), 0.000897613)]


def _cpp(x, y):
    return (x - 1, 7 - y)


def _lt(robot, opp, terminal=False):
    return LaserTagState(I(*robot), I(*opp), jnp.asarray(terminal))


def test_lasertag_matches_despot_cpp_observation_probabilities():
    m = make_lasertag(obstacles=[_cpp(*c) for c in _CPP_OBSTACLES])
    states = LaserTagState(jnp.asarray([_cpp(*r) for r, _, _ in _CPP_CASES], jnp.int32),
                           jnp.tile(I(*_cpp(11, 1)), (len(_CPP_CASES), 1)),
                           jnp.zeros((len(_CPP_CASES),), bool))
    obs = jnp.asarray([o for _, o, _ in _CPP_CASES], jnp.int32)
    lp = jax.jit(jax.vmap(lambda o, s: m.obs_log_prob(o, s, jnp.int32(0))))(obs, states)
    np.testing.assert_allclose(np.exp(np.asarray(lp)), [p for _, _, p in _CPP_CASES], rtol=1e-4)


def test_lasertag_readings_pmf_sums_to_one_and_matches_draws(lt):
    m = lt.m
    s = _lt((5, 3), (8, 3))
    d = m.beam_lengths(s)
    # hand count on the default map: N (5,4)..(5,6) then the wall; E (6,3), (7,3) then
    # the opponent; S (5,2)..(5,0); W (4,3)..(0,3); NE (6,4), (7,5), (8,6); SE (6,2)
    # then the obstacle (7,1); SW (4,2) then (3,1); NW (4,4), (3,5), (2,6)
    np.testing.assert_array_equal(m.clear_cells(s), [3, 2, 3, 5, 3, 1, 1, 3])
    r = jnp.arange(0, 20)
    pmf = np.exp(np.asarray(jax.vmap(lambda dd: m.reading_log_probs(dd, r))(d)))   # [8, 20]
    np.testing.assert_allclose(pmf.sum(axis=1), 1.0, atol=1e-5)
    draws = np.asarray(lt.obs_n(_keys(), s, jnp.int32(0)))
    for beam in range(8):
        freq = np.bincount(draws[:, beam], minlength=20)[:20] / len(draws)
        np.testing.assert_allclose(freq, pmf[beam], atol=0.02)
    # the whole observation's probability is the product of the beams' pmfs
    o = draws[0]
    lp = float(lt.lp(jnp.asarray(o), s, jnp.int32(0)))
    assert lp == pytest.approx(float(np.sum(np.log(pmf[np.arange(8), o]))), rel=1e-4)


def test_lasertag_transitions_rewards_and_same_cell(lt):
    m, key = lt.m, jax.random.key(0)        # obstacles include (7, 1) and (9, 1)
    # opponent east of the robot on its row: +x 0.4, +y 0.2, -y 0.2, stay 0.2
    dest, prob = m.opponent_moves(I(2, 4), I(5, 4))
    want = {(5, 5): 0.2, (5, 3): 0.2, (6, 4): 0.4, (5, 4): 0.2}
    got = {}
    for dd, p in zip(np.asarray(dest).tolist(), np.asarray(prob).tolist()):
        got[tuple(dd)] = got.get(tuple(dd), 0.0) + p
    assert {k: v for k, v in got.items() if v > 0} == pytest.approx(want)
    # opponent at (8, 1) fleeing east into the obstacle (9, 1): that mass stays
    dest, prob = m.opponent_moves(I(2, 0), I(8, 1))
    stay = np.asarray(prob)[np.all(np.asarray(dest) == [8, 1], axis=1)].sum()
    assert stay == pytest.approx(0.2 + 0.4)
    nxt = lt.trans_n(_keys(), _lt((2, 4), (5, 4)), jnp.int32(1))
    assert np.all(np.asarray(nxt.robot) == [3, 4])
    opp = np.asarray(nxt.opponent)
    assert np.mean(np.all(opp == [6, 4], axis=1)) == pytest.approx(0.4, abs=0.02)
    # the robot is blocked by obstacles ((3, 0) east of (2, 0)) and walls
    assert np.asarray(lt.trans(key, _lt((2, 0), (9, 6)), jnp.int32(1)).robot).tolist() == [2, 0]
    assert np.asarray(lt.trans(key, _lt((0, 0), (9, 6)), jnp.int32(3)).robot).tolist() == [0, 0]
    # tag: +10 and terminal on the opponent's cell, -10 and no move elsewhere
    s = _lt((5, 3), (5, 3))
    s2 = lt.trans(key, s, jnp.int32(4))
    assert bool(s2.terminal) and float(lt.reward(s, jnp.int32(4), s2)) == 10.0
    assert np.all(np.asarray(lt.obs_n(_keys(), s2, jnp.int32(4))) == -1)
    assert float(lt.lp(jnp.full((8,), -1, jnp.int32), s2, jnp.int32(4))) == 0.0
    assert float(lt.lp(jnp.zeros((8,), jnp.int32), s2, jnp.int32(4))) == -np.inf
    miss = _lt((5, 3), (8, 3))
    assert float(lt.reward(miss, jnp.int32(4), miss)) == -10.0
    assert np.asarray(lt.trans(key, miss, jnp.int32(4)).robot).tolist() == [5, 3]
    assert float(lt.reward(miss, jnp.int32(0), miss)) == -1.0
    # the terminal state is absorbing and pays nothing
    s3 = lt.trans(key, s2, jnp.int32(0))
    assert bool(s3.terminal) and float(lt.reward(s2, jnp.int32(0), s3)) == 0.0


def test_lasertag_initial_states_and_obs_key():
    f = _Fns(make_lasertag(seed=3))
    m = f.m
    assert int(np.asarray(m.obstacles).sum()) == 8
    init = f.init_n(_keys())
    # uniform over all 77 cells, obstacles included (LaserTag.jl's LTInitialBelief)
    for cells in (np.asarray(init.robot), np.asarray(init.opponent)):
        freq = np.bincount(cells[:, 1] * 11 + cells[:, 0], minlength=77) / N
        np.testing.assert_allclose(freq, 1 / 77, atol=0.006)
    lp = float(m.init_log_prob(jax.tree_util.tree_map(lambda x: x[0], init)))
    assert lp == pytest.approx(-2 * math.log(77))
    assert float(m.init_log_prob(_lt((11, 0), (0, 0)))) == -np.inf
    obs = jax.jit(jax.vmap(m.observe, (0, 0, None)))(_keys(seed=1), init, jnp.int32(0))
    keys = np.asarray(jax.jit(jax.vmap(m.obs_key))(obs))
    assert len(set(keys.tolist())) == len({tuple(o) for o in np.asarray(obs).tolist()})


# ----------------------------------------------------------------------------------
# Simple Light Dark
# ----------------------------------------------------------------------------------
def test_simple_lightdark_dynamics_and_rewards(sld):
    t = lambda s, a: int(sld.trans(None, jnp.int32(s), jnp.int32(a)))  # noqa: E731
    assert [t(5, 4), t(55, 4), t(-58, 0), t(3, 1), t(3, 3)] == [15, 60, -60, 2, 4]
    assert t(7, 2) == 61 and bool(sld.term(jnp.int32(61)))
    assert t(61, 4) == 61 and not bool(sld.term(jnp.int32(60)))
    r = lambda s, a: float(sld.reward(jnp.int32(s), jnp.int32(a), jnp.int32(0)))  # noqa: E731
    assert [r(0, 2), r(3, 2), r(0, 1), r(61, 2)] == [100.0, -100.0, -1.0, 0.0]
    init = np.asarray(sld.init_n(_keys()))
    assert init.min() == -30 and init.max() == 30
    freq = np.bincount(init + 30) / len(init)
    np.testing.assert_allclose(freq, 1 / 61, atol=0.006)


@pytest.mark.parametrize("sp", [0, 9, 25])
def test_simple_lightdark_observation_density(sld, sp):
    sd = abs(sp - 10) + 1e-4
    grid = np.linspace(sp - 12 * sd, sp + 12 * sd, 20001)
    lp = np.asarray(jax.jit(jax.vmap(sld.m.obs_log_prob, (0, None, None)))(
        jnp.asarray(grid, jnp.float32), jnp.int32(sp), jnp.int32(0)))
    assert np.trapezoid(np.exp(lp), grid) == pytest.approx(1.0, abs=1e-4)
    np.testing.assert_allclose(lp, stats.norm.logpdf(grid, sp, sd), rtol=1e-4, atol=1e-4)
    draws = np.asarray(sld.obs_n(_keys(), jnp.int32(sp), jnp.int32(0)))
    assert draws.mean() == pytest.approx(sp, abs=4 * sd / math.sqrt(N) + 1e-6)
    assert draws.std() == pytest.approx(sd, rel=0.03)
    assert int(sld.m.obs_key(jnp.float32(-2.5))) == -3 and int(sld.m.obs_key(jnp.float32(7.99))) == 7


def test_simple_lightdark_exact_belief_is_bayes_rule():
    m = make_simple_lightdark()
    b = envs.make_exact_belief("simple-lightdark", m)
    b2 = jax.jit(lambda b: b.update(jax.random.key(0), m, jnp.int32(4), jnp.float32(12.0)))(b)
    states = np.arange(-60, 62)
    prior = np.where((states >= -20) & (states <= 40), 1.0, 0.0)      # uniform -30..30, +10
    lik = stats.norm.pdf(12.0, states, np.abs(states - 10) + 1e-4)
    want = prior * lik / np.sum(prior * lik)
    np.testing.assert_array_equal(np.asarray(b2.states), states)
    np.testing.assert_allclose(np.asarray(b2.probs), want, atol=1e-6)


# ----------------------------------------------------------------------------------
# Sub Hunt
# ----------------------------------------------------------------------------------
def _sub(own, target, goal, aware=False, killed=False):
    return SubState(I(*own), I(*target), jnp.int32(goal), jnp.asarray(aware), jnp.asarray(killed))


def test_beam_index_follows_the_half_open_45_degree_beams():
    # (0, 45] is beam 0, ..., (315, 360] is beam 7; a bearing of 0 is 360 degrees
    edges = {(1, 0): 7, (1, 1): 0, (0, 1): 1, (-1, 1): 2, (-1, 0): 3, (-1, -1): 4,
             (0, -1): 5, (1, -1): 6, (0, 0): 7, (2, 1): 0, (1, 2): 1, (-3, 1): 3}
    got = jax.jit(jax.vmap(beam_index))(jnp.asarray(list(edges), jnp.int32))
    assert np.asarray(got).tolist() == list(edges.values())
    pts = np.random.default_rng(0).normal(size=(2000, 2)).astype(np.float32)
    ang = np.mod(np.arctan2(pts[:, 1], pts[:, 0]), 2 * np.pi)
    want = np.clip(np.ceil(8 * ang / (2 * np.pi)).astype(int) - 1, 0, 7)
    np.testing.assert_array_equal(jax.jit(jax.vmap(beam_index))(jnp.asarray(pts)), want)


def test_subhunt_transitions_kill_and_goal(sub):
    m, key = sub.m, jax.random.key(0)
    s = _sub((10, 10), (5, 1), goal=0)                       # heading north
    nxt = sub.trans_n(_keys(), s, jnp.int32(1))
    assert np.all(np.asarray(nxt.own) == [13, 10])
    tgt = np.asarray(nxt.target)
    for cell, p in (((5, 3), 0.5), ((4, 2), 0.25), ((6, 2), 0.25)):
        assert np.mean(np.all(tgt == cell, axis=1)) == pytest.approx(p, abs=0.02)
    assert np.asarray(sub.trans(key, _sub((19, 2), (5, 1), 0), jnp.int32(1)).own).tolist() \
        == [20, 2]                                           # clamped to the sea
    ping = sub.trans(key, s, jnp.int32(4))
    assert bool(ping.aware) and np.asarray(ping.own).tolist() == [10, 10]
    # engage within kill_radius: certain when unaware, 0.6 when aware, none out of range
    near = _sub((10, 10), (11, 11), goal=1)
    assert np.all(np.asarray(sub.trans_n(_keys(), near, jnp.int32(5)).killed))
    k2 = sub.trans(key, near, jnp.int32(5))
    assert float(sub.reward(near, jnp.int32(5), k2)) == 100.0 and bool(sub.term(k2))
    aware = _sub((10, 10), (11, 11), goal=1, aware=True)
    frac = np.mean(np.asarray(sub.trans_n(_keys(), aware, jnp.int32(5)).killed))
    assert frac == pytest.approx(0.6, abs=0.02)
    far = _sub((10, 10), (12, 12), goal=1)                   # distance 2.83 > 2
    assert not np.any(np.asarray(sub.trans_n(_keys(), far, jnp.int32(5)).killed))
    assert float(sub.reward(far, jnp.int32(0), far)) == 0.0
    # goal edges: N at y == 20, E at x == 20, S at y == 1, W at x == 1
    for goal, target in ((0, (4, 20)), (1, (20, 4)), (2, (4, 1)), (3, (1, 4))):
        assert bool(sub.term(_sub((10, 10), target, goal)))
        assert not bool(sub.term(_sub((10, 10), (4, 4), goal)))
    init = sub.init_n(_keys())
    assert np.all(np.asarray(init.own) == 10)
    g, t = np.asarray(init.goal), np.asarray(init.target)
    edge = np.where(g == 0, t[:, 1] == 1, np.where(g == 1, t[:, 0] == 1,
                    np.where(g == 2, t[:, 1] == 20, t[:, 0] == 20)))
    assert edge.all() and np.allclose(np.bincount(g) / N, 0.25, atol=0.02)


def test_subhunt_observation_model(sub):
    near = _sub((10, 10), (12, 11), goal=1)                  # distance √5 <= 3, beam 0
    far = _sub((10, 10), (16, 10), goal=1)
    d = math.sqrt(5)
    cases = [(near, 4, 0, (d, 0.5), (20.0, 0.5)), (near, 0, 0, (d, 0.5), (3.0, 5.0)),
             (far, 0, None, None, (3.0, 5.0)), (far, 4, 7, (6.0, 0.5), (20.0, 0.5))]
    rng = np.random.default_rng(1)
    for s, a, beam, on, off in cases:
        mean, std = np.full(8, off[0]), np.full(8, off[1])
        if beam is not None:
            mean[beam], std[beam] = on
        o = rng.normal(mean, std).astype(np.float32)
        lp = float(sub.lp(jnp.asarray(o), s, jnp.int32(a)))
        assert lp == pytest.approx(stats.norm.logpdf(o, mean, std).sum(), rel=1e-5)
        draws = np.asarray(sub.obs_n(_keys(), s, jnp.int32(a)))
        np.testing.assert_allclose(draws.mean(0), mean, atol=4 * std.max() / math.sqrt(N))
        np.testing.assert_allclose(draws.std(0), std, rtol=0.04)
    # the density integrates to one along a beam (the others' factors held fixed)
    o = jnp.zeros((8,), jnp.float32)
    grid = np.linspace(-40, 40, 8001)
    f = jax.jit(jax.vmap(lambda v: sub.m.obs_log_prob(o.at[3].set(v), near, jnp.int32(0))))(
        jnp.asarray(grid, jnp.float32))
    rest = stats.norm.logpdf(np.zeros(8), [d] + [3.0] * 7, [0.5] + [5.0] * 7)
    assert np.trapezoid(np.exp(np.asarray(f, np.float64) - (rest.sum() - rest[3])), grid) == \
        pytest.approx(1.0, abs=1e-3)


# ----------------------------------------------------------------------------------
# VDP Tag
# ----------------------------------------------------------------------------------
def test_vdptag_target_flow_against_scipy(vdp):
    f = lambda t, p: [2.0 * (p[0] - p[0] ** 3 / 3 - p[1]), p[0] / 2.0]  # noqa: E731
    flow = jax.jit(vdp.m.next_ml_target)
    for p0 in ([0.5, -1.0], [2.0, 1.5], [-3.0, 3.0]):
        ref = integrate.solve_ivp(f, (0, 0.5), p0, rtol=1e-10, atol=1e-12).y[:, -1]
        np.testing.assert_allclose(flow(F(*p0)), ref, atol=2e-3 * max(1.0, np.abs(ref).max()))
    draws = np.asarray(vdp.trans_n(_keys(), VDPTagState(F(0.0, 0.0), F(0.5, -1.0)),
                                   F(0.0, 0.0)).target)
    np.testing.assert_allclose(draws.mean(0), flow(F(0.5, -1.0)), atol=0.003)
    np.testing.assert_allclose(draws.std(0), 0.05, rtol=0.04)


def test_vdptag_barriers_rewards_and_terminal(vdp):
    far, key = F(-3.5, -3.5), jax.random.key(0)
    free = jax.jit(make_vdptag(barriers=False).transition)

    def move(agent, angle, fn=vdp.trans):
        return np.asarray(fn(key, VDPTagState(F(*agent), far), F(angle, 0.0)).agent)

    # eastward across the +y barrier (x = 0, y in [0.2, 3.0]) at y = 1: stopped at x = 0
    got = move((-0.2, 1.0), 0.0)
    assert got[0] == pytest.approx(0.0, abs=1e-4) and got[0] < 0 and got[1] == pytest.approx(1.0)
    # below the barrier's start (y = 0.1 < 0.2) the move is free
    np.testing.assert_allclose(move((-0.2, 0.1), 0.0), [0.3, 0.1], atol=1e-6)
    # northward across the +x barrier (y = 0, x in [0.2, 3.0]) at x = 2
    got = move((2.0, -0.3), math.pi / 2)
    assert got[1] == pytest.approx(0.0, abs=1e-4) and got[1] < 0
    np.testing.assert_allclose(move((-0.2, 1.0), 0.0, free), [0.3, 1.0], atol=1e-6)
    # rewards: -1 a step, -5 more for looking, +100 on a tag; tagged states are terminal
    s = VDPTagState(F(0.0, 0.0), F(2.0, 2.0))
    tagged = VDPTagState(F(1.0, 1.0), F(1.05, 1.0))
    assert float(vdp.reward(s, F(1.0, 0.2), s)) == -1.0
    assert float(vdp.reward(s, F(1.0, 0.7), s)) == -6.0
    assert float(vdp.reward(s, F(1.0, 0.0), tagged)) == 100.0
    assert bool(vdp.term(tagged)) and not bool(vdp.term(s))
    assert float(vdp.reward(tagged, F(1.0, 0.0), tagged)) == 0.0
    init = vdp.init_n(_keys())
    assert np.all(np.asarray(init.agent) == 0.0)
    t = np.asarray(init.target)
    assert t.min() >= -4 and t.max() <= 4 and np.allclose(t.mean(0), 0.0, atol=0.1)
    # discretised actions: i < n moves at (i + 0.5) 2π / n, i >= n also looks
    md = make_vdptag(num_angles=4)
    assert md.num_actions == 8
    angle, look = md.decode_action(jnp.int32(5))
    assert float(angle) == pytest.approx(1.5 * math.pi / 2) and bool(look)
    assert float(md.reward(s, jnp.int32(5), s)) == -6.0


def test_vdptag_observation_model(vdp):
    sp = VDPTagState(F(0.0, 0.0), F(-1.0, 2.0))               # bearing 116.6°: beam 2
    d = math.sqrt(5.0)
    rng = np.random.default_rng(2)
    for look, beam_std in ((0.9, 0.1), (0.1, 5.0)):
        mean = np.full(8, 1.0)
        mean[2] = d
        std = np.full(8, 5.0)
        std[2] = beam_std
        o = rng.normal(mean, std).astype(np.float32)
        lp = float(vdp.lp(jnp.asarray(o), sp, F(0.0, look)))
        assert lp == pytest.approx(stats.norm.logpdf(o, mean, std).sum(), rel=1e-5)
        draws = np.asarray(vdp.obs_n(_keys(), sp, F(0.0, look)))
        np.testing.assert_allclose(draws.mean(0), mean, atol=4 * 5.0 / math.sqrt(N))
        np.testing.assert_allclose(draws.std(0), std, rtol=0.04)
    o = jnp.asarray(rng.normal(size=8), jnp.float32)
    assert np.asarray(vdp.m.obs_bins(o)).tolist() == \
        np.floor(np.asarray(o) / 0.5).astype(int).tolist()
    assert int(vdp.m.obs_key(o)) == int(vdp.m.obs_key(o + 0.0)) != \
        int(vdp.m.obs_key(o.at[0].add(0.5)))


# ----------------------------------------------------------------------------------
# all four: determinism, batching, the runner, the registry, bad arguments
# ----------------------------------------------------------------------------------
_ENVS = {"lasertag": jnp.int32(1), "simple-lightdark": jnp.int32(3), "subhunt": jnp.int32(4),
         "vdptag": F(1.0, 0.7), "vdptag-6": jnp.int32(7)}


@pytest.mark.parametrize("name", sorted(_ENVS))
def test_same_key_same_result_and_vmap_equals_loop(name):
    m, a = envs.make(name), _ENVS[name]
    keys = _keys(4, 5)
    states = jax.vmap(m.init_state)(keys)
    step = jax.jit(jax.vmap(lambda k, s: m.step(k, s, a)))
    out, again = step(keys, states), step(keys, states)
    jax.tree_util.tree_map(np.testing.assert_array_equal, out, again)
    single = jax.jit(lambda k, s: m.step(k, s, a))
    for i in range(4):
        one = single(keys[i], jax.tree_util.tree_map(lambda x: x[i], states))
        jax.tree_util.tree_map(lambda b, x: np.testing.assert_allclose(b[i], x, rtol=1e-6),
                               out, one)
    lp = jax.vmap(lambda o, s: m.obs_log_prob(o, s, a))(out.observation, out.next_state)
    assert np.all(np.isfinite(np.asarray(lp)))


def test_default_beliefs_are_1000_particles():
    """(Random-policy episodes of every registered name, single against batched, run in
    tests/test_envs.py's conformance suite.)"""
    for name in ("lasertag", "simple-lightdark", "subhunt", "vdptag"):
        belief = envs.make_belief(name, jax.random.key(0), envs.make(name))
        assert isinstance(belief, Particles) and belief.num_particles == 1000, name


def test_bad_constructor_arguments_name_the_setting():
    with pytest.raises(ValueError, match="radius"):
        make_simple_lightdark(radius=0)
    with pytest.raises(ValueError, match="obs_bin"):
        make_simple_lightdark(obs_bin=0.0)
    with pytest.raises(ValueError, match="discount"):
        make_subhunt(discount=1.5)
    with pytest.raises(ValueError, match="p_aware_kill"):
        make_subhunt(p_aware_kill=1.2)
    with pytest.raises(ValueError, match="size"):
        make_subhunt(size=1)
    with pytest.raises(ValueError, match="obstacles"):
        make_lasertag(obstacles=[(11, 0)])
    with pytest.raises(ValueError, match="seed"):
        make_lasertag(obstacles=[(1, 1)], seed=0)
    with pytest.raises(ValueError, match="reading_std"):
        make_lasertag(reading_std=0.0)
    with pytest.raises(ValueError, match="num_angles"):
        make_vdptag(num_angles=-1)
    with pytest.raises(ValueError, match="meas_std"):
        make_vdptag(meas_std=-5.0)
    with pytest.raises(ValueError, match="action"):
        envs.make("lasertag").step(jax.random.key(0), envs.make("lasertag").init_state(
            jax.random.key(0)), jnp.int32(5))
    with pytest.raises(AttributeError, match="action_spec"):
        make_vdptag().num_actions
