"""RockSample: hand-checked rules, the sensor formula, layouts, and the (7, 8)
instance compared entry by entry with the SARSOP distribution's POMDPX file."""
from __future__ import annotations

import re
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import pomdpjax as pj
from pomdpjax.beliefs import Particles
from pomdpjax.envs.rocksample import (CHECK_0, EAST, NORTH, OBS_BAD, OBS_GOOD, OBS_NONE, SAMPLE,
                                      SOUTH, STANDARD_LAYOUTS, WEST, RockSampleState,
                                      make_rocksample)

DATA = Path(__file__).parents[1] / ".." / "shared" / "data" / "pomdp"
POMDPX = DATA / "RockSample_7_8.pomdpx"


@pytest.fixture(scope="module")
def rs78():
    return pj.make("rocksample-7-8")


def state(x, y, rocks, terminal=False):
    return RockSampleState(jnp.asarray([x, y], jnp.int32), jnp.asarray(rocks, bool), jnp.asarray(terminal))


_JIT: dict[int, object] = {}


def step(model, s, a, seed=0):
    """``model.step`` through one jitted function per model (compiled once)."""
    if id(model) not in _JIT:
        _JIT[id(model)] = (model, jax.jit(model.step))
    return _JIT[id(model)][1](jax.random.key(seed), s, jnp.int32(a))


# ----- layouts ----------------------------------------------------------------------
def test_standard_layouts_match_reference():
    m = pj.make("rocksample-7-8")
    assert m.size == 7 and m.num_rocks == 8 and m.num_actions == 13
    np.testing.assert_array_equal(m.start, [0, 3])
    np.testing.assert_array_equal(m.rock_positions, [(2, 0), (0, 1), (3, 1), (6, 3), (2, 4), (3, 4), (5, 5), (1, 6)])
    m = pj.make("rocksample-11-11")
    np.testing.assert_array_equal(m.start, [0, 5])
    np.testing.assert_array_equal(m.rock_positions, [(0, 3), (0, 7), (1, 8), (2, 4), (3, 3), (3, 8), (4, 3),
                                                     (5, 8), (6, 1), (9, 3), (9, 9)])
    assert set(STANDARD_LAYOUTS) == {(7, 8), (11, 11)}


def test_seeded_random_layouts():
    a, b = pj.make("rocksample-5-3", seed=0), pj.make("rocksample-5-3", seed=0)
    np.testing.assert_array_equal(a.rock_positions, b.rock_positions)
    layouts = {tuple(map(tuple, np.asarray(pj.make("rocksample-5-3", seed=s).rock_positions))) for s in range(6)}
    assert len(layouts) > 1, "different seeds should give different layouts"
    for s in range(6):
        m = pj.make("rocksample-6-10", seed=s)
        r = np.asarray(m.rock_positions)
        assert len({tuple(x) for x in r}) == 10
        assert np.all((r >= 0) & (r < 6))
        assert not any(np.all(x == np.asarray(m.start)) for x in r)
        np.testing.assert_array_equal(m.start, [0, 3])


def test_bad_arguments_are_named():
    with pytest.raises(ValueError, match=r"k \(number of rocks\) must be in \[1, 3\]"):
        make_rocksample(2, 4)
    with pytest.raises(ValueError, match=r"rocks\[1\] = \(5, 0\) is off the grid"):
        make_rocksample(4, 2, rocks=[(0, 0), (5, 0)])
    with pytest.raises(ValueError, match=r"rocks\[1\] = \(1, 1\) repeats rocks\[0\]"):
        make_rocksample(4, 2, rocks=[(1, 1), (1, 1)])
    with pytest.raises(ValueError, match=r"rocks must have shape \[k=2, 2\]"):
        make_rocksample(4, 2, rocks=[(1, 1)])
    with pytest.raises(ValueError, match=r"12545 states: as_tabular supports at most 2048"):
        pj.make("rocksample-7-8").as_tabular()


# ----- rules, by hand -----------------------------------------------------------------------
def test_moves_and_off_grid(rs78):
    s = state(0, 3, [True] * 8)
    out = step(rs78, s, NORTH)                      # north is y - 1
    np.testing.assert_array_equal(out.next_state.position, [0, 2])
    assert float(out.reward) == 0.0 and int(out.observation) == OBS_NONE
    out = step(rs78, s, SOUTH)
    np.testing.assert_array_equal(out.next_state.position, [0, 4])
    out = step(rs78, s, EAST)
    np.testing.assert_array_equal(out.next_state.position, [1, 3])
    out = step(rs78, s, WEST)                       # off the grid to the west
    assert float(out.reward) == -100.0 and not bool(out.done)
    np.testing.assert_array_equal(out.next_state.position, [0, 3])
    out = step(rs78, state(3, 0, [True] * 8), NORTH)
    assert float(out.reward) == -100.0 and not bool(out.done)
    np.testing.assert_array_equal(out.next_state.position, [3, 0])
    out = step(rs78, state(3, 6, [True] * 8), SOUTH)
    assert float(out.reward) == -100.0
    np.testing.assert_array_equal(out.next_state.position, [3, 6])


def test_east_exit_is_terminal_and_absorbing(rs78):
    out = step(rs78, state(6, 2, [False] * 8), EAST)
    assert float(out.reward) == 10.0 and bool(out.done) and bool(rs78.is_terminal(out.next_state))
    assert int(out.observation) == OBS_NONE
    t = out.next_state
    for a in range(rs78.num_actions):
        o = step(rs78, t, a)
        assert float(o.reward) == 0.0 and bool(o.done)
        assert int(rs78.state_index(o.next_state)) == rs78.num_states - 1


def test_sampling(rs78):
    good = [True, False, True, True, True, True, True, True]
    out = step(rs78, state(2, 0, good), SAMPLE)     # rock 0 at (2, 0), good
    assert float(out.reward) == 10.0
    np.testing.assert_array_equal(out.next_state.rocks, [False] + good[1:])
    out2 = step(rs78, out.next_state, SAMPLE)       # now bad
    assert float(out2.reward) == -10.0
    out = step(rs78, state(0, 1, good), SAMPLE)     # rock 1 at (0, 1), bad
    assert float(out.reward) == -10.0
    np.testing.assert_array_equal(out.next_state.rocks, good)
    out = step(rs78, state(1, 1, good), SAMPLE)     # no rock at (1, 1)
    assert float(out.reward) == -100.0 and not bool(out.done)
    np.testing.assert_array_equal(out.next_state.position, [1, 1])
    np.testing.assert_array_equal(out.next_state.rocks, good)


def test_check_accuracy_formula(rs78):
    # rover (0, 0), rock 0 at (2, 0): d = 2
    np.testing.assert_allclose(rs78.check_accuracy(jnp.array([0, 0]), 0), (1 + 2 ** (-2 / 20)) / 2, rtol=1e-6)
    # rover (6, 6), rock 7 at (1, 6): d = 5; rock 3 at (6, 3): d = 3
    np.testing.assert_allclose(rs78.check_accuracy(jnp.array([6, 6]), 7), (1 + 2 ** (-5 / 20)) / 2, rtol=1e-6)
    np.testing.assert_allclose(rs78.check_accuracy(jnp.array([4, 5]), 0), (1 + 2 ** (-np.sqrt(29) / 20)) / 2,
                               rtol=1e-6)
    np.testing.assert_allclose(rs78.check_accuracy(jnp.array([2, 0]), 0), 1.0)


def test_check_frequencies_at_distance_20():
    m = make_rocksample(21, 1, rocks=[(20, 10)], start=(0, 10))   # d = 20: correct w.p. 3/4
    n = 20000
    for good, truth in ((True, OBS_GOOD), (False, OBS_BAD)):
        s = state(0, 10, [good])
        obs = jax.vmap(lambda k: m.observe(k, s, jnp.int32(CHECK_0)))(jax.random.split(jax.random.key(1), n))
        obs = np.asarray(obs)
        assert set(np.unique(obs)) <= {OBS_GOOD, OBS_BAD}
        freq = np.mean(obs == truth)
        assert abs(freq - 0.75) < 4 * np.sqrt(0.75 * 0.25 / n), freq
        np.testing.assert_allclose(np.exp(m.obs_log_prob(truth, s, CHECK_0)), 0.75, rtol=1e-6)
        np.testing.assert_allclose(np.exp(m.obs_log_prob(OBS_GOOD + OBS_BAD - truth, s, CHECK_0)), 0.25, rtol=1e-6)
        assert np.exp(m.obs_log_prob(OBS_NONE, s, CHECK_0)) == 0.0


def test_initial_distribution(rs78):
    n = 4000
    s = jax.vmap(rs78.init_state)(jax.random.split(jax.random.key(0), n))
    assert np.all(np.asarray(s.position) == [0, 3]) and not np.any(np.asarray(s.terminal))
    freq = np.asarray(s.rocks).mean(0)
    assert np.all(np.abs(freq - 0.5) < 4 * np.sqrt(0.25 / n)), freq
    m = pj.make("rocksample-4-2")
    p = np.exp(np.asarray(jax.vmap(m.init_log_prob)(m.enumerate_states())))
    np.testing.assert_allclose(p.sum(), 1.0, atol=1e-6)
    assert np.count_nonzero(p) == 4


def test_enumeration_round_trip():
    m = pj.make("rocksample-4-2")
    st = m.enumerate_states()
    np.testing.assert_array_equal(jax.vmap(m.state_index)(st), np.arange(m.num_states))
    assert m.num_states == 65 and bool(st.terminal[-1]) and not np.any(np.asarray(st.terminal[:-1]))


def test_legal_moves_only_mask():
    m = make_rocksample(7, 8, legal_moves_only=True)
    mask = np.asarray(m.legal_actions(state(0, 0, [True] * 8)))
    # north and west leave the grid; no rock at (0, 0); east always legal; checks legal
    np.testing.assert_array_equal(mask[:5], [False, True, True, False, False])
    assert mask[5:].all()
    mask = np.asarray(m.legal_actions(state(6, 3, [True] * 8)))   # rock 3 here, east exits
    np.testing.assert_array_equal(mask[:5], [True, True, True, True, True])
    assert np.asarray(pj.make("rocksample-7-8").legal_actions(state(0, 0, [True] * 8))).all()


def test_particle_belief_after_a_check_matches_bayes(rs78):
    """Rejection-filter posterior of rock 0 after one 'good' check from the start
    (d = sqrt(13)): P(good) = p_correct, within 4 standard errors at N = 4000."""
    n = 4000
    b = Particles.from_model(jax.random.key(0), rs78, n)
    b2 = jax.jit(lambda b: b.update(jax.random.key(1), rs78, jnp.int32(CHECK_0), jnp.int32(OBS_GOOD)))(b)
    p = float(rs78.check_accuracy(jnp.array([0, 3]), 0))
    np.testing.assert_allclose(p, (1 + 2 ** (-np.sqrt(13) / 20)) / 2, rtol=1e-6)
    frac = float(np.asarray(b2.states.rocks)[:, 0].mean())
    assert abs(frac - p) < 4 * np.sqrt(p * (1 - p) / n) + 0.01, (frac, p)
    assert int(b2.num_invented) == 0


# ----- comparison with RockSample_7_8.pomdpx ----------------------------------------------------
def _entries(text: str, section: str):
    body = text[text.index(f"<{section}>"): text.index(f"</{section}>")]
    return re.findall(r"<Instance>\s*(.*?)\s*</Instance>\s*<(?:Prob|Value)Table>\s*(.*?)\s*</", body, re.S)


@pytest.fixture(scope="module")
def pomdpx_text():
    if not POMDPX.exists():
        pytest.skip(f"shared data not found: {POMDPX}")
    return POMDPX.read_text()


#: the file's action names -> ours. The file's "amn" increases y (our SOUTH).
FILE_ACTIONS = {"amn": SOUTH, "ams": NORTH, "ame": EAST, "amw": WEST, "as": SAMPLE,
                **{f"ac{i}": CHECK_0 + i for i in range(8)}}


def _cell(name: str):
    return int(name[1]), int(name[2])


def test_pomdpx_check_probabilities(rs78, pomdpx_text):
    count = 0
    for inst, table in _entries(pomdpx_text, "ObsFunction"):
        parts = inst.split()
        if not parts[0].startswith("ac") or parts[1] == "st":
            continue
        i = int(parts[0][2:])
        x, y = _cell(parts[1])
        vals = [float(v) for v in table.split()]          # [P(ogood|bad) P(obad|bad) P(ogood|good) P(obad|good)]
        np.testing.assert_allclose(rs78.check_accuracy(jnp.array([x, y]), i), vals[1], atol=2e-6,
                                   err_msg=f"check {i} from ({x}, {y})")
        np.testing.assert_allclose(vals[2], vals[1], atol=1e-9)
        count += 1
    assert count == 8 * 49


def test_pomdpx_rewards_and_moves(rs78, pomdpx_text):
    """Rewards agree everywhere; positions agree except where the file sends the
    -100 cases (off-grid moves other than east, sampling without a rock) to its
    terminal state, while REFERENCE.md (and this model) keep the rover in place."""
    rewards = {}
    for inst, table in _entries(pomdpx_text, "RewardFunction"):
        parts = inst.split()
        rewards[(parts[0], parts[1], tuple(parts[2:]))] = float(table)

    def file_reward(act, cell, rocks_good):
        r = 0.0
        for (a, c, rk), v in rewards.items():
            if a == act and c == cell and all(t == "*" or (t == "good") == g for t, g in zip(rk, rocks_good)):
                r = v
        return r

    moved = 0
    diffs = 0
    for inst, table in _entries(pomdpx_text, "StateTransitionFunction"):
        parts = inst.split()
        if len(parts) != 3 or parts[0] == "*" or parts[1] == "st" or float(table) != 1.0:
            continue
        act, src, dst = parts
        x, y = _cell(src)
        for rocks_good in ([True] * 8, [False] * 8):
            s = state(x, y, rocks_good)
            out = step(rs78, s, FILE_ACTIONS[act])
            want_r = file_reward(act, src, rocks_good)
            assert float(out.reward) == want_r, (act, src, rocks_good)
            if want_r == -100.0:
                assert dst == "st"
                np.testing.assert_array_equal(out.next_state.position, [x, y])
                assert not bool(out.done)
                diffs += 1
            elif dst == "st":
                assert bool(out.done), (act, src)
            else:
                np.testing.assert_array_equal(out.next_state.position, _cell(dst), err_msg=f"{act} {src}")
                assert not bool(out.done)
        moved += 1
    assert moved == 13 * 49
    assert diffs == 2 * (3 * 7 + 41)   # 21 off-grid non-east moves, 41 rock-free cells, both rock settings
