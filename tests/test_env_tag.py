"""Tag: the tabular export equals TagAvoid.pomdp (parsed here), the opponent's move
frequencies match its probabilities, and the rewards and observations by hand."""
from __future__ import annotations

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import pomdpjax as pj
from pomdpjax.envs.tag import (CELLS, EAST, NEIGHBORS, NORTH, SEEN, SOUTH, TAG, WEST, TagState,
                               make_tag)

DATA = Path(__file__).parents[1] / ".." / "shared" / "data" / "pomdp"
TAG_FILE = DATA / "TagAvoid.pomdp"

#: (robot, opponent) cells whose opponent moves in TagAvoid.pomdp break the file's
#: own rule (0.4 / 0.4 away, 0.2 stay, ties split, walls stay) that its other
#: 837 configurations follow; see docs/envs.md.
FILE_ANOMALIES = {(19, 19), (25, 23), (27, 24), (27, 27)}


def parse_pomdp(path: Path):
    """A small reader for the subset of Cassandra's format that TagAvoid.pomdp uses
    (``T: a : s : s' p``, ``O: a : s' : o p``, ``R: a : s : * : * r``, with ``*``
    wildcards; later lines override earlier ones)."""
    lines = path.read_text().splitlines()
    names = {}
    for ln in lines:
        for k in ("states", "actions", "observations"):
            if ln.startswith(k + ":"):
                names[k] = ln.split(":", 1)[1].split()
    idx = {k: {n: i for i, n in enumerate(v)} for k, v in names.items()}
    S, A, O = (len(names[k]) for k in ("states", "actions", "observations"))
    T, Ob, R = np.zeros((A, S, S)), np.zeros((A, S, O)), np.zeros((A, S))
    b0 = None

    def sel(tok, kind):
        return slice(None) if tok == "*" else idx[kind][tok]

    for i, raw in enumerate(lines):
        ln = raw.strip()
        if ln.startswith("start:"):
            rest = ln[6:].split() or lines[i + 1].split()
            b0 = np.array([float(x) for x in rest])
        elif ln[:2] in ("T:", "O:", "R:"):
            f = [t.strip() for t in ln[2:].split(":")]
            if ln[0] == "R":
                assert f[2] == "*" and f[3].split()[0] == "*", ln
                R[sel(f[0], "actions"), sel(f[1], "states")] = float(f[3].split()[1])
                continue
            tgt, p = f[2].split()
            if ln[0] == "T":
                T[sel(f[0], "actions"), sel(f[1], "states"), sel(tgt, "states")] = float(p)
            else:
                Ob[sel(f[0], "actions"), sel(f[1], "states"), sel(tgt, "observations")] = float(p)
    return names, T, Ob, R, b0


@pytest.fixture(scope="module")
def model():
    return pj.make("tag")


@pytest.fixture(scope="module")
def tab(model):
    return model.as_tabular()


@pytest.fixture(scope="module")
def file_model():
    if not TAG_FILE.exists():
        pytest.skip(f"shared data not found: {TAG_FILE}")
    return parse_pomdp(TAG_FILE)


def test_map():
    assert CELLS.shape == (29, 2)
    # cell 15 is (5, 1): north of it is 20, the foot of the 3-wide tower
    assert NEIGHBORS[15, NORTH] == 20 and NEIGHBORS[20, SOUTH] == 15
    assert NEIGHBORS[0, WEST] == 0 and NEIGHBORS[9, EAST] == 9 and NEIGHBORS[10, NORTH] == 10
    assert NEIGHBORS[28, NORTH] == 28 and NEIGHBORS[26, WEST] == 26 and NEIGHBORS[22, EAST] == 22


def test_sizes_match_file(model, file_model):
    names, T, O, R, b0 = file_model
    assert len(names["states"]) == model.num_states == 870
    assert len(names["actions"]) == model.num_actions == 5
    assert len(names["observations"]) == model.num_obs == 30
    assert [a.lower() for a in names["actions"]] == ["north", "south", "east", "west", "catch"]


def test_tabular_export_equals_file(model, tab, file_model):
    _, T, O, R, b0 = file_model
    mine_T = np.asarray(tab.T, np.float64)
    np.testing.assert_allclose(np.asarray(tab.b0), b0 / b0.sum(), atol=1e-7)
    np.testing.assert_allclose(np.asarray(tab.O), O, atol=1e-7)
    # transitions: equal everywhere except the file's four anomalous configurations
    diff = np.abs(mine_T - T).max(axis=(0, 2))            # per source state
    bad = {divmod(int(s), 30) for s in np.flatnonzero(diff > 1e-5)}
    assert bad == FILE_ANOMALIES
    # ... and there the file's rows are still distributions over the same robot cell
    for r, o in FILE_ANOMALIES:
        s = r * 30 + o
        np.testing.assert_allclose(T[:4, s].sum(-1), 1.0, atol=1e-5)
        for a in range(4):
            robots = {j // 30 for j in np.flatnonzero(T[a, s] > 0)} | {j // 30 for j in np.flatnonzero(mine_T[a, s] > 0)}
            assert robots == {int(NEIGHBORS[r, a])}
    # rewards: R[a, s] equal on the non-terminal states; the terminal (tagged) states pay 0 here
    term = np.asarray(tab.terminal)
    assert term.sum() == 29 and np.all(np.flatnonzero(term) % 30 == 29)
    mine_R = np.asarray(tab.R)
    np.testing.assert_allclose(mine_R[:, ~term, :], np.broadcast_to(R[:, ~term, None], mine_R[:, ~term, :].shape))
    assert np.all(mine_R[:, term, :] == 0)


def test_opponent_move_frequencies(model):
    """Sampled opponent moves against the probabilities stated in the file's rule:
    0.4 away along x, 0.4 away along y, 0.2 stay; ties split 0.2 / 0.2; walls stay."""
    cases = {
        # (robot, opponent): {next opponent cell: probability}, robot moving NORTH
        (0, 15): {15: 0.2, 16: 0.4, 20: 0.4},          # away east and north
        (0, 1): {1: 0.4, 2: 0.4, 11: 0.2},             # same row: north 0.2, south blocked
        (0, 0): {0: 0.6, 1: 0.2, 10: 0.2},             # same cell: everything split
        (20, 0): {0: 1.0},                             # cornered: west and south blocked
        (20, 13): {12: 0.4, 3: 0.4, 13: 0.2},          # away west and south
        (9, 13): {12: 0.4, 13: 0.6},                   # away west; north of 13 is a wall
    }
    n = 20000
    draw = jax.jit(lambda keys, s: jax.vmap(lambda k: model.transition(k, s, jnp.int32(NORTH)))(keys))
    for (r, o), want in cases.items():
        s = TagState(jnp.int32(r), jnp.int32(o), jnp.asarray(False))
        nxt = draw(jax.random.split(jax.random.key(r * 31 + o), n), s)
        opp = np.asarray(nxt.opponent)
        assert np.all(np.asarray(nxt.robot) == NEIGHBORS[r, NORTH])
        assert set(np.unique(opp)) <= set(want), (r, o, np.unique(opp))
        for cell, p in want.items():
            f = np.mean(opp == cell)
            assert abs(f - p) <= 4 * np.sqrt(p * (1 - p) / n) + 1e-9, (r, o, cell, f, p)
            np.testing.assert_allclose(
                np.exp(model.transition_log_prob(TagState(jnp.int32(NEIGHBORS[r, NORTH]), jnp.int32(cell),
                                                          jnp.asarray(False)), s, NORTH)), p, rtol=1e-5)


def test_tag_rewards_and_terminal(model):
    k = jax.random.key(0)
    s = TagState(jnp.int32(7), jnp.int32(7), jnp.asarray(False))
    out = model.step(k, s, jnp.int32(TAG))
    assert float(out.reward) == 10.0 and bool(out.done)
    assert int(model.state_index(out.next_state)) == 7 * 30 + 29
    assert int(out.observation) == 7
    after = model.step(k, out.next_state, jnp.int32(NORTH))
    assert float(after.reward) == 0.0 and bool(after.done)
    s = TagState(jnp.int32(7), jnp.int32(8), jnp.asarray(False))
    out = model.step(k, s, jnp.int32(TAG))                 # failed tag: -10, nothing moves
    assert float(out.reward) == -10.0 and not bool(out.done)
    assert int(out.next_state.robot) == 7 and int(out.next_state.opponent) == 8
    out = model.step(k, s, jnp.int32(WEST))
    assert float(out.reward) == -1.0


def test_observations(model):
    k = jax.random.key(0)
    seen = TagState(jnp.int32(12), jnp.int32(12), jnp.asarray(False))
    apart = TagState(jnp.int32(12), jnp.int32(3), jnp.asarray(False))
    assert int(model.observe(k, seen, jnp.int32(EAST))) == SEEN
    assert int(model.observe(k, apart, jnp.int32(EAST))) == 12
    assert float(model.obs_log_prob(jnp.int32(SEEN), seen, EAST)) == 0.0
    assert float(model.obs_log_prob(jnp.int32(12), seen, EAST)) == -np.inf


def test_initial_distribution(model):
    s = jax.vmap(model.init_state)(jax.random.split(jax.random.key(0), 29 * 29 * 20))
    robot, opp = np.asarray(s.robot), np.asarray(s.opponent)
    assert robot.min() == 0 and robot.max() == 28 and opp.min() == 0 and opp.max() == 28
    assert not np.any(np.asarray(s.tagged))
    counts = np.bincount(robot, minlength=29)
    assert np.all(np.abs(counts / len(robot) - 1 / 29) < 5 * np.sqrt((1 / 29) / len(robot)))
    lp = np.exp(np.asarray(jax.vmap(model.init_log_prob)(model.enumerate_states())))
    np.testing.assert_allclose(lp.sum(), 1.0, atol=1e-5)


def test_bad_p_away():
    with pytest.raises(ValueError, match=r"p_away must be a probability in \[0, 1\], got 1.5"):
        make_tag(p_away=1.5)
