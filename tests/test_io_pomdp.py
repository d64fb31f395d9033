"""Cassandra .pomdp reader and writer: grammar, hand-computed arrays, errors, round trips."""
from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pomdpjax.models.io import PomdpParseError, load_model, read_pomdp, write_pomdp
from pomdpjax.models.sparse import SparseTabularPOMDP, to_sparse
from pomdpjax.models.tabular import TabularPOMDP, tabular_pomdp

DATA = Path(__file__).parents[1] / ".." / "shared" / "data" / "pomdp"
needs_data = pytest.mark.skipif(not DATA.is_dir(), reason=f"shared data folder {DATA} is absent")

# Every construct of the grammar; expected arrays worked out by hand below.
GRAMMAR = """\
# a comment line
discount : 0.9   # a trailing comment
values: cost
states: a b c
actions: x y
observations: 2
start include: a c
T: x
identity
T: y : a
0.2 0.3
0.5
T: y : b uniform
T: y : c : * 0
T: y : c : a 1.0
O: *
uniform
O: y : c : 1 0.75
O: y : c : 0 0.25
O: x : a
1.0 0.0
R: * : * : * : * 1
R: x : a : a : 0 4
R: x : a : a : 1 8
R: y : b : *
2 6
R: y : c
1 1
2 2
3 3
"""


def grammar_expected():
    T = np.zeros((2, 3, 3))
    T[0] = np.eye(3)
    T[1, 0] = [0.2, 0.3, 0.5]
    T[1, 1] = 1 / 3
    T[1, 2] = [1.0, 0.0, 0.0]
    O = np.full((2, 3, 2), 0.5)
    O[1, 2] = [0.25, 0.75]
    O[0, 0] = [1.0, 0.0]
    R = np.ones((2, 3, 3))
    R[0, 0, 0] = 4.0          # O(o=0 | x, a) = 1: the reward of observation 0
    R[1, 1, :2] = 0.5 * 2 + 0.5 * 6
    R[1, 1, 2] = 0.25 * 2 + 0.75 * 6
    R[1, 2] = [1.0, 2.0, 3.0]
    return T, O, -R, np.array([0.5, 0.0, 0.5])   # values: cost -> rewards negated


def test_grammar_gives_hand_computed_arrays():
    m = read_pomdp(io.StringIO(GRAMMAR))
    assert isinstance(m, TabularPOMDP)
    T, O, R, b0 = grammar_expected()
    np.testing.assert_allclose(m.T, T, rtol=1e-7)
    np.testing.assert_allclose(m.O, O, rtol=1e-7)
    np.testing.assert_allclose(m.R, R, rtol=1e-7)
    np.testing.assert_allclose(m.b0, b0)
    assert m.discount == 0.9
    assert m.state_names == ("a", "b", "c") and m.action_names == ("x", "y")
    assert m.obs_names is None and m.num_obs == 2
    assert not np.asarray(m.terminal).any()


COUNTED = """\
discount: 0.5
values: reward
states: 2
actions: 2
observations: 2
start: 1
T: 0
0.5 0.5
0.25 0.75
T: 1 : 0
reset
T: 1 : 1 reset
O: 0
1 0
0 1
O: 1
uniform
R: 0 : 1 : * : * 3
"""


def test_counted_indices_matrix_form_and_reset():
    m = read_pomdp(io.StringIO(COUNTED))
    np.testing.assert_allclose(m.b0, [0.0, 1.0])
    np.testing.assert_allclose(m.T[0], [[0.5, 0.5], [0.25, 0.75]])
    np.testing.assert_allclose(m.T[1], [[0.0, 1.0], [0.0, 1.0]])    # reset: the start distribution
    np.testing.assert_allclose(m.O[0], np.eye(2))
    np.testing.assert_allclose(m.O[1], 0.5)
    np.testing.assert_allclose(m.R[0], [[0, 0], [3, 3]])
    np.testing.assert_allclose(m.R[1], 0)
    assert m.state_names is None and m.discount == 0.5


HEAD3 = "discount: 0.95\nvalues: reward\nstates: s0 s1 s2\nactions: 1\nobservations: 1\n"
TAIL3 = "T: * identity\nO: * uniform\n"


@pytest.mark.parametrize("start, b0", [
    ("start: 0.2 0.3 0.5", [0.2, 0.3, 0.5]),
    ("start: 2", [0, 0, 1]),
    ("start: s1", [0, 1, 0]),
    ("start: uniform", [1 / 3] * 3),
    ("start include: s0 2", [0.5, 0, 0.5]),
    ("start exclude: s0", [0, 0.5, 0.5]),
    ("", [1 / 3] * 3),
])
def test_start_forms(start, b0):
    m = read_pomdp(io.StringIO(HEAD3 + start + "\n" + TAIL3))
    np.testing.assert_allclose(m.b0, b0, rtol=1e-7)


def test_observation_dependent_reward_folds_into_its_expectation():
    text = HEAD3.replace("observations: 1", "observations: 3") + (
        "T: * identity\nO: 0 : * \n0.5 0.3 0.2\nR: 0 : * : * \n10 -20 5\n")
    m = read_pomdp(io.StringIO(text))
    np.testing.assert_allclose(m.R[0], 0.5 * 10 - 0.3 * 20 + 0.2 * 5, rtol=1e-6)


def _err(text, **kw):
    with pytest.raises(PomdpParseError) as e:
        read_pomdp(io.StringIO(text), **kw)
    return e.value


BAD = HEAD3.replace("s0 s1 s2", "a b c").replace("actions: 1", "actions: x y")


@pytest.mark.parametrize("body, line, pattern", [
    ("T: x : zz : a 1.0\n", 6, r"unknown state 'zz': expected one of a, b, c, an index in \[0, 3\) or '\*'"),
    ("T: 5 : a : a 1.0\n", 6, r"action index 5 is out of range: expected \[0, 2\)"),
    ("T: y : a\n0.2 0.3\nO: * uniform\n", 7, r"expects a row of 3 probabilities, 'uniform' or 'reset'; found 2"),
    ("T: y\n1 0 0\n0 1 0\n", 7, r"expects a 3x3 matrix \(9 probabilities\).*found 6 numbers"),
    ("T: y : a : b\n", 6, r"expected a transition probability, found end of file"),
    ("Q: 1 2\n", 6, r"expected one of discount:, values:"),
    ("O: x : a reset\n", 6, r"'reset' is only allowed in T: entries"),
    ("R: x\n1 2 3\n", 7, r"expected ':' and a start state"),
    ("start: 0.5 0.5\n", 6, r"start: expected 3 probabilities, a state"),
    ("T: * identity\nvalues: reward\n", 7, r"'values:' must come before the first T:"),
])
def test_malformed_input_names_file_line_and_expectation(body, line, pattern):
    e = _err(BAD + body)
    assert e.line == line, str(e)
    assert str(e).startswith(f"<stream>:{line}: ")
    assert e.path == "<stream>"
    import re
    assert re.search(pattern, str(e)), str(e)


def test_error_names_the_file(tmp_path):
    p = tmp_path / "broken.pomdp"
    p.write_text("discount: 2\n")
    with pytest.raises(PomdpParseError, match=r"broken\.pomdp:1: discount 2\.0 is out of range"):
        load_model(p)
    p.write_text("discount: 0.9\nstates: 2\nT: * identity\n")
    with pytest.raises(PomdpParseError, match=r"broken\.pomdp:3: 'actions:' must be declared before T"):
        load_model(p)
    with pytest.raises(ValueError, match=r"expected a \.pomdp or \.pomdpx file"):
        load_model(tmp_path / "model.txt")


def test_rows_that_do_not_sum_to_one():
    body = BAD + "T: * identity\nT: y : b\n0.2 0.2 0.2\nO: * uniform\n"
    e = _err(body)
    assert "T row (action=y (1), state=b (1)) sums to 0.6" in str(e)
    assert "renormalize=True" in str(e)
    m = read_pomdp(io.StringIO(body), renormalize=True)
    np.testing.assert_allclose(m.T[1, 1], [1 / 3] * 3, rtol=1e-6)
    e = _err(BAD + "T: * identity\nO: * uniform\nO: x : c : 0 0.9\n")
    assert "O row (action=x (0), end-state=c (2)) sums to 0.9" in str(e)
    e = _err(BAD + "T: * identity\nT: x : a : b -0.5\nO: * uniform\n", renormalize=True)
    assert "T row (action=x (0), state=a (0)) holds a negative entry -0.5" in str(e)
    # within 1e-6 is accepted as written
    m = read_pomdp(io.StringIO(BAD + "T: * identity\nT: x : a : a 1.000001\nO: * uniform\n"))
    assert float(m.T[0, 0, 0]) == np.float32(1.000001)
    e = _err(BAD + "T: * identity\nT: x : a : a 1.0000021\nO: * uniform\n")
    assert "T row (action=x (0), state=a (0)) sums to 1.0000021" in str(e)


def _same(m1, m2, fields):
    for f in fields:
        np.testing.assert_array_equal(np.asarray(getattr(m1, f)), np.asarray(getattr(m2, f)), err_msg=f)


DENSE_FIELDS = ("T", "O", "R", "b0", "terminal")
SPARSE_FIELDS = ("next_states", "next_probs", "O", "R", "b0", "terminal")


def _round_trip(m, **kw):
    buf = io.StringIO()
    write_pomdp(m, buf)
    return read_pomdp(io.StringIO(buf.getvalue()), **kw), buf.getvalue()


def test_round_trip_grammar_file_and_terminal_states():
    m = read_pomdp(io.StringIO(GRAMMAR))
    m2, text = _round_trip(m)
    _same(m, m2, DENSE_FIELDS)
    assert (m2.discount, m2.state_names, m2.action_names, m2.obs_names) == (
        m.discount, m.state_names, m.action_names, m.obs_names)
    term = tabular_pomdp(m.T, m.O, m.R, m.b0, m.discount, [False, True, False],
                         state_names=m.state_names)
    t2, text = _round_trip(term)
    assert "# pomdpjax-terminal: b" in text
    np.testing.assert_array_equal(t2.terminal, [False, True, False])


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), S=st.integers(1, 7), A=st.integers(1, 3), Ob=st.integers(1, 4),
       scale=st.sampled_from([1e-30, 1e-3, 1.0, 1e6]))
def test_round_trip_random_float32_models_is_exact(seed, S, A, Ob, scale):
    rng = np.random.default_rng(seed)
    T = rng.random((A, S, S)) ** 3 * (rng.random((A, S, S)) < 0.6)
    T[:, :, 0] += 1e-3
    T /= T.sum(-1, keepdims=True)
    O = rng.random((A, S, Ob))
    O /= O.sum(-1, keepdims=True)
    R = rng.normal(size=(A, S, S)) * scale
    R[:, :, -1] = R[:, :, 0]       # some constant rows
    b0 = rng.random(S)
    b0 /= b0.sum()
    names = [f"st{i}" for i in range(S)] if seed % 2 else None
    m = tabular_pomdp(T, O, R, b0, 0.95, rng.random(S) < 0.3, state_names=names,
                      obs_names=["o:bad name"] * Ob if Ob > 1 and seed % 3 == 0 else None)
    m2, _ = _round_trip(m)
    _same(m, m2, DENSE_FIELDS)
    assert m2.state_names == m.state_names and m2.discount == m.discount
    sp = to_sparse(m)
    sp2, _ = _round_trip(sp, sparse=True)
    assert isinstance(sp2, SparseTabularPOMDP)
    _same(sp, sp2, SPARSE_FIELDS)


def test_sparse_reading_matches_dense_reading():
    dense = read_pomdp(io.StringIO(GRAMMAR))
    sp = read_pomdp(io.StringIO(GRAMMAR), sparse=True)
    assert isinstance(sp, SparseTabularPOMDP)
    ref = to_sparse(dense)
    _same(sp, ref, ("next_states", "next_probs", "O", "b0", "terminal"))
    np.testing.assert_allclose(sp.R, ref.R, rtol=1e-6)
    # a later single entry overwrites part of an earlier row; a later row clears it
    text = BAD + ("T: * identity\nT: x : a : b 0.5\nT: x : a : a 0.5\n"
                  "T: y : c : b 0.3\nT: y : c\n0 0 1\nO: * uniform\n")
    for sparse in (False, True):
        m = read_pomdp(io.StringIO(text), sparse=sparse)
        T = m.to_dense().T if sparse else m.T
        np.testing.assert_allclose(T[0, 0], [0.5, 0.5, 0.0])
        np.testing.assert_allclose(T[1, 2], [0.0, 0.0, 1.0])
        np.testing.assert_allclose(T[1, 1], [0.0, 1.0, 0.0])


def test_absorbing_zero_reward_states_are_terminal():
    text = HEAD3.replace("actions: 1", "actions: 2") + (
        "T: * identity\nT: 1 : s0 : s0 0\nT: 1 : s0 : s1 1\nO: * uniform\nR: * : s2 : * : * 1\n")
    m = read_pomdp(io.StringIO(text))
    np.testing.assert_array_equal(m.terminal, [False, True, False])   # s0 moves, s2 pays
    assert not np.asarray(read_pomdp(io.StringIO(text), detect_terminal=False).terminal).any()


# ----- the shared benchmark files -------------------------------------------------------
SIZES = {"Tiger": (2, 3, 2), "Hallway": (60, 5, 21), "Hallway2": (92, 5, 17), "TagAvoid": (870, 5, 30)}


@pytest.fixture(scope="module")
def shared_models():
    if not DATA.is_dir():
        pytest.skip(f"shared data folder {DATA} is absent")
    return {name: load_model(DATA / f"{name}.pomdp") for name in SIZES}


@needs_data
def test_every_shared_file_parses(shared_models):
    files = sorted(p.name for p in DATA.iterdir() if p.suffix in (".pomdp", ".pomdpx"))
    assert files, "no model files in the shared folder"
    for f in files:
        m = load_model(DATA / f)
        assert m.discount == 0.95, f
        assert isinstance(m, (TabularPOMDP, SparseTabularPOMDP))
    for name, (S, A, Ob) in SIZES.items():
        m = shared_models[name]
        assert (m.num_states, m.num_actions, m.num_obs) == (S, A, Ob), name
        T = np.asarray(m.T, np.float64)
        np.testing.assert_allclose(T.sum(-1), 1.0, atol=2e-6)
        np.testing.assert_allclose(np.asarray(m.O, np.float64).sum(-1), 1.0, atol=2e-6)
        np.testing.assert_allclose(float(np.asarray(m.b0, np.float64).sum()), 1.0, atol=2e-6)


@needs_data
def test_shared_tiger_is_the_classic_tiger(shared_models):
    m = shared_models["Tiger"]
    np.testing.assert_array_equal(m.T, [np.eye(2), np.full((2, 2), 0.5), np.full((2, 2), 0.5)])
    np.testing.assert_allclose(m.O[0], [[0.85, 0.15], [0.15, 0.85]])
    np.testing.assert_array_equal(m.expected_reward(), [[-1, -1], [-100, 10], [10, -100]])
    assert m.state_names == ("tiger-left", "tiger-right")
    assert m.action_names == ("listen", "open-left", "open-right")


@needs_data
def test_shared_hallway_and_tag_spot_checks(shared_models):
    h = shared_models["Hallway"]
    # "T: 1 : 0 : 5 0.05" and "T: 1 : 0 : 0 0.95"; goal states 56..59 pay 1 on entry
    assert float(h.T[1, 0, 5]) == np.float32(0.05) and float(h.T[1, 0, 0]) == np.float32(0.95)
    np.testing.assert_array_equal(np.asarray(h.R)[:, :, 56:], 1.0)
    np.testing.assert_array_equal(np.asarray(h.R)[:, :, :56], 0.0)
    t = shared_models["TagAvoid"]
    assert t.action_names == ("North", "South", "East", "West", "Catch")
    R = np.asarray(t.expected_reward())
    np.testing.assert_allclose(R[:4], -1.0, atol=2e-6)   # every move costs 1 (rows sum to 1 +- 1e-6)
    assert set(np.unique(np.round(R[4], 4)).tolist()) <= {-10.0, 0.0, 10.0}


@needs_data
def test_shared_files_round_trip_exactly(shared_models):
    for name, m in shared_models.items():
        m2, _ = _round_trip(m)
        _same(m, m2, DENSE_FIELDS)
        assert m2.state_names == m.state_names and m2.action_names == m.action_names, name
        assert m2.obs_names == m.obs_names, name


@needs_data
def test_shared_hallway_sparse_equals_dense(shared_models):
    m = shared_models["Hallway"]
    sp = read_pomdp(DATA / "Hallway.pomdp", sparse=True)
    ref = to_sparse(m)
    _same(sp, ref, ("next_states", "next_probs", "O", "b0", "terminal"))
    np.testing.assert_allclose(sp.R, ref.R, rtol=1e-6, atol=1e-7)


@needs_data
@pytest.mark.slow
def test_cli_eval_on_a_pomdp_file(capsys):
    from pomdpjax.cli import main

    rc = main(["eval", "--env", str(DATA / "Tiger.pomdp"), "--solver", "random", "--episodes", "100",
               "--max-steps", "20", "--json"])
    assert rc in (0, None)
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out["episodes"] == 100 and out["mean_steps"] == 20
    # uniformly random play on Tiger: a step pays -1, -100 or 10 (mean -30.33, sd 49.5),
    # so 20 steps average -606.7 with a standard error of 49.5 * sqrt(20 / 100) = 22.1
    assert abs(out["mean_return"] - 20 * (-91 / 3)) < 5 * 22.1


def test_the_grammar_example_in_the_docs_parses():
    doc = Path(__file__).parents[1] / "docs" / "formats.md"
    if not doc.exists():
        pytest.skip("docs/formats.md is absent")
    block = "discount: 0.95" + doc.read_text().split("```\ndiscount: 0.95", 1)[1].split("```", 1)[0]
    m = read_pomdp(io.StringIO(block))
    np.testing.assert_allclose(m.b0, [0.5, 0.0, 0.5])                 # start include: left right
    np.testing.assert_allclose(m.T[1], [[0.2, 0.3, 0.5], [0.5, 0.0, 0.5], [0.5, 0.5, 0.0]], rtol=1e-6)
    np.testing.assert_allclose(m.expected_reward(), [[-1, -1, -1], [-100, 0, 0]])
