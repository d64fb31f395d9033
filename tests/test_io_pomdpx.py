"""POMDPX reader: factored tables flattened, checked against hand-built products."""
from __future__ import annotations

import io
import time
from pathlib import Path

import numpy as np
import pytest

from pomdpjax.models.io import PomdpParseError, load_model, read_pomdp, read_pomdpx
from pomdpjax.models.sparse import SparseTabularPOMDP, to_sparse
from pomdpjax.models.tabular import TabularPOMDP

DATA = Path(__file__).parents[1] / ".." / "shared" / "data" / "pomdp"
needs_data = pytest.mark.skipif(not DATA.is_dir(), reason=f"shared data folder {DATA} is absent")


def factored(pos_init="0.2 0.3 0.5", go_table="0.2 0.8 0 0 0.2 0.8 0 0 1", door_table="0.9 0.1 0 1",
             extra_entry="", param_type="TBL", pos_values="p0 p1 p2", extra_func=""):
    """Two state variables (pos fully observable, door hidden), one sensor."""
    return f"""<?xml version="1.0" encoding="ISO-8859-1"?>
<pomdpx version="1.0" id="toy">
<Discount>0.9</Discount>
<Variable>
  <StateVar vnamePrev="pos_0" vnameCurr="pos_1" fullyObs="true"><ValueEnum>{pos_values}</ValueEnum></StateVar>
  <StateVar vnamePrev="door_0" vnameCurr="door_1" fullyObs="false"><NumValues>2</NumValues></StateVar>
  <ObsVar vname="sensor"><ValueEnum>quiet beep</ValueEnum></ObsVar>
  <ActionVar vname="act"><ValueEnum>stay go</ValueEnum></ActionVar>
  <RewardVar vname="r1"/>
  <RewardVar vname="r2"/>
</Variable>
<InitialStateBelief>
  <CondProb><Var>pos_0</Var><Parent>null</Parent>
    <Parameter type="TBL"><Entry><Instance>-</Instance><ProbTable>{pos_init}</ProbTable></Entry></Parameter>
  </CondProb>
  <CondProb><Var>door_0</Var><Parent>null</Parent>
    <Parameter type="TBL"><Entry><Instance>-</Instance><ProbTable>uniform</ProbTable></Entry></Parameter>
  </CondProb>
</InitialStateBelief>
<StateTransitionFunction>
  <CondProb><Var>pos_1</Var><Parent>act pos_0</Parent>
    <Parameter type="{param_type}">
      <Entry><Instance>stay - -</Instance><ProbTable>identity</ProbTable></Entry>
      <Entry><Instance>go - -</Instance><ProbTable>{go_table}</ProbTable></Entry>{extra_entry}
    </Parameter>
  </CondProb>
  <CondProb><Var>door_1</Var><Parent>door_0</Parent>
    <Parameter type="TBL">
      <Entry><Instance>- -</Instance><ProbTable>{door_table}</ProbTable></Entry>
    </Parameter>
  </CondProb>
</StateTransitionFunction>
<ObsFunction>
  <CondProb><Var>sensor</Var><Parent>act door_1</Parent>
    <Parameter type="TBL">
      <Entry><Instance>* s0 -</Instance><ProbTable>0.7 0.3</ProbTable></Entry>
      <Entry><Instance>* s1 -</Instance><ProbTable>0.1 0.9</ProbTable></Entry>
      <Entry><Instance>go s1 -</Instance><ProbTable>0.4 0.6</ProbTable></Entry>
    </Parameter>
  </CondProb>
</ObsFunction>
<RewardFunction>
  <Func><Var>r1</Var><Parent>act pos_0</Parent>
    <Parameter type="TBL">
      <Entry><Instance>go *</Instance><ValueTable>-1</ValueTable></Entry>
      <Entry><Instance>stay p2</Instance><ValueTable>5</ValueTable></Entry>
    </Parameter>
  </Func>
  <Func><Var>r2</Var><Parent>door_1</Parent>
    <Parameter type="TBL">
      <Entry><Instance>-</Instance><ValueTable>0 2</ValueTable></Entry>
    </Parameter>
  </Func>{extra_func}
</RewardFunction>
</pomdpx>
"""


GO = np.array([[0.2, 0.8, 0.0], [0.0, 0.2, 0.8], [0.0, 0.0, 1.0]])
DOOR = np.array([[0.9, 0.1], [0.0, 1.0]])
SENSOR = {0: np.array([[0.7, 0.3], [0.1, 0.9]]), 1: np.array([[0.7, 0.3], [0.4, 0.6]])}  # [act][door', o]


def expected_flat(pos_observed: bool):
    """Flat state s = 2 * pos + door; flat observation o = 3 * sensor + pos' when observed."""
    T = np.stack([np.kron(np.eye(3), DOOR), np.kron(GO, DOOR)])
    O = []
    for a in range(2):
        sens = np.tile(SENSOR[a], (3, 1))                        # [s'=(pos', door'), sensor]
        if pos_observed:
            onehot = np.repeat(np.eye(3), 2, axis=0)              # [s', pos']
            O.append((sens[:, :, None] * onehot[:, None, :]).reshape(6, 6))
        else:
            O.append(sens)
    O = np.stack(O)
    f1 = np.array([[0, 0, 5], [-1, -1, -1]], float)              # [act, pos]
    f2 = np.array([0.0, 2.0])                                     # [door']
    R = np.repeat(f1, 2, axis=1)[:, :, None] + np.tile(f2, 3)[None, None, :]
    return T, O, R


def test_factored_model_flattens_to_the_product():
    m = read_pomdpx(io.StringIO(factored()))
    assert isinstance(m, TabularPOMDP)
    T, O, R = expected_flat(pos_observed=True)
    np.testing.assert_allclose(m.T, T, rtol=1e-6)
    np.testing.assert_allclose(m.O, O, rtol=1e-6)
    np.testing.assert_allclose(m.expected_reward(), (T * R).sum(-1), rtol=1e-6)
    np.testing.assert_allclose(m.b0, np.kron([0.2, 0.3, 0.5], [0.5, 0.5]), rtol=1e-6)
    assert m.discount == 0.9
    assert m.state_names == ("p0.s0", "p0.s1", "p1.s0", "p1.s1", "p2.s0", "p2.s1")
    assert m.obs_names[:4] == ("quiet.p0", "quiet.p1", "quiet.p2", "beep.p0")
    assert m.action_names == ("stay", "go")


def test_implied_fully_observable_variable_is_left_out_of_the_observation():
    # known start and deterministic moves: the position is a function of the actions taken
    m = read_pomdpx(io.StringIO(factored(pos_init="1 0 0", go_table="0 1 0 0 0 1 0 0 1")))
    assert m.num_obs == 2 and m.obs_names == ("quiet", "beep")
    _, O, _ = expected_flat(pos_observed=False)
    np.testing.assert_allclose(m.O, O, rtol=1e-6)


def test_observation_dependent_reward_is_folded_in():
    func = """
  <Func><Var>r2</Var><Parent>act sensor</Parent>
    <Parameter type="TBL"><Entry><Instance>go -</Instance><ValueTable>3 -7</ValueTable></Entry></Parameter>
  </Func>"""
    text = factored(extra_func=func)
    T, O, R = expected_flat(pos_observed=True)
    sensor_of_o = np.arange(6) // 3                                  # o = 3 * sensor + pos'
    f3 = np.array([[0.0, 0.0], [3.0, -7.0]])[:, sensor_of_o]          # [act, o]
    R = R + np.einsum("ato,ao->at", O, f3)[:, None, :]
    for sparse in (False, True):
        m = read_pomdpx(io.StringIO(text), sparse=sparse)
        np.testing.assert_allclose(m.expected_reward(), (T * R).sum(-1), rtol=1e-6, atol=1e-6)


def test_sparse_flattening_equals_dense():
    text = factored()
    dense = read_pomdpx(io.StringIO(text))
    sp = read_pomdpx(io.StringIO(text), sparse=True)
    assert isinstance(sp, SparseTabularPOMDP)
    ref = to_sparse(dense)
    for f in ("next_states", "next_probs", "O", "b0", "terminal"):
        np.testing.assert_array_equal(np.asarray(getattr(sp, f)), np.asarray(getattr(ref, f)), err_msg=f)
    np.testing.assert_allclose(sp.R, ref.R, rtol=1e-6)
    assert sp.num_successors == 4                  # 2 positions x 2 door values


@pytest.mark.parametrize("kw, line, pattern", [
    (dict(go_table="0.2 0.8 0"), 24, r"expected 9 numbers \(one per combination of the '-' positions\), found 3"),
    (dict(extra_entry="\n      <Entry><Instance>go p7 -</Instance><ProbTable>1 0 0</ProbTable></Entry>"), 25,
     r"'p7' is not a value of pos_0 \(expected one of p0 p1 p2, '\*' or '-'\)"),
    (dict(extra_entry="\n      <Entry><Instance>go -</Instance><ProbTable>1 0 0</ProbTable></Entry>"), 25,
     r"expected 3 values \(act pos_0 pos_1\), found 2"),
    (dict(param_type="DD"), 22, r"Parameter type 'DD' is not supported"),
    (dict(door_table="0.9 0.1 0 x"), 29, r"'x' is not a number"),
    (dict(go_table="0.2 0.8 0 0 0.2 0.7 0 0 1"), None,
     r"<StateTransitionFunction> pos_1 row \(act=go \(1\), pos_0=p1 \(1\)\) sums to 0\.9"),
    (dict(pos_init="0.2 0.3 0.4"), None, r"<InitialStateBelief> pos_0 sums to 0\.9"),
])
def test_malformed_tables_name_the_line_and_what_was_expected(kw, line, pattern):
    with pytest.raises(PomdpParseError, match=pattern) as e:
        read_pomdpx(io.StringIO(factored(**kw)))
    assert e.value.line == line, str(e.value)


def test_renormalize_and_malformed_xml(tmp_path):
    m = read_pomdpx(io.StringIO(factored(go_table="0.2 0.8 0 0 0.2 0.7 0 0 1")), renormalize=True)
    np.testing.assert_allclose(np.asarray(m.T)[1, 2:4].sum(-1), 1.0, rtol=1e-6)
    p = tmp_path / "bad.pomdpx"
    p.write_text(factored().replace("</Discount>", "</Discoun>"))
    with pytest.raises(PomdpParseError, match=r"bad\.pomdpx:3: not well-formed XML: mismatched tag"):
        load_model(p)


# ----- shared files ---------------------------------------------------------------------------
@needs_data
def test_tiger_pomdpx_equals_tiger_pomdp():
    a = read_pomdp(DATA / "Tiger.pomdp")
    b = read_pomdpx(DATA / "Tiger.pomdpx")
    for f in ("T", "O", "R", "b0", "terminal"):
        np.testing.assert_array_equal(np.asarray(getattr(a, f)), np.asarray(getattr(b, f)), err_msg=f)
    assert (a.discount, a.state_names, a.action_names, a.obs_names) == (
        b.discount, b.state_names, b.action_names, b.obs_names)


@pytest.fixture(scope="module")
def rocksample():
    if not DATA.is_dir():
        pytest.skip(f"shared data folder {DATA} is absent")
    t0 = time.perf_counter()
    m = load_model(DATA / "RockSample_7_8.pomdpx")
    return m, time.perf_counter() - t0


ROCKS = [(2, 0), (0, 1), (3, 1), (6, 3), (2, 4), (3, 4), (5, 5), (1, 6)]   # REFERENCE.md


def rs_index(x, y, good=()):
    """Flat index: robot position (file order s00 s01 .. s66 st, x major) then rock0..rock7 bits."""
    return (x * 7 + y) * 256 + sum(1 << (7 - i) for i in good)


@needs_data
def test_rocksample_sizes_and_rows(rocksample):
    m, seconds = rocksample
    assert isinstance(m, SparseTabularPOMDP)
    # (49 positions + the exit position) x 2^8 rock states; 13 actions; 2 observations
    assert (m.num_states, m.num_actions, m.num_obs) == (50 * 256, 13, 2)
    assert m.num_successors == 1                       # RockSample is deterministic
    np.testing.assert_allclose(np.asarray(m.next_probs, np.float64).sum(-1), 1.0, atol=1e-6)
    np.testing.assert_allclose(np.asarray(m.O, np.float64).sum(-1), 1.0, atol=1e-6)
    b0 = np.asarray(m.b0)
    start = [rs_index(0, 3) + k for k in range(256)]   # start (0, 3), rocks uniform
    np.testing.assert_allclose(b0[start], 1 / 256, rtol=1e-6)
    assert np.count_nonzero(b0) == 256
    assert int(np.asarray(m.terminal).sum()) == 256    # the exit position, absorbing, reward 0
    assert np.asarray(m.terminal)[49 * 256:].all()
    assert seconds < 30, f"parsing took {seconds:.1f} s"


@needs_data
def test_rocksample_rewards_and_dynamics_follow_the_rules(rocksample):
    m, _ = rocksample
    act = {n: i for i, n in enumerate(m.action_names)}
    R, ns, O = np.asarray(m.R), np.asarray(m.next_states)[..., 0], np.asarray(m.O)
    for i, (x, y) in enumerate(ROCKS):
        good, bad = rs_index(x, y, good=[i]), rs_index(x, y)
        assert R[act["as"], good] == 10.0 and R[act["as"], bad] == -10.0
        assert ns[act["as"], good] == bad                          # a sampled rock turns bad
        assert ns[act["as"], bad] == bad
    assert R[act["as"], rs_index(0, 0)] == -100.0                  # no rock at (0, 0)
    for y in range(7):
        assert R[act["ame"], rs_index(6, y)] == 10.0               # exit east: +10, terminal
        assert m.state_names[ns[act["ame"], rs_index(6, y)]].startswith("st.")
        assert R[act["amw"], rs_index(0, y)] == -100.0             # any other move off the grid
    assert R[act["amn"], rs_index(3, 3)] == 0.0 and R[act["ac3"], rs_index(3, 3)] == 0.0
    np.testing.assert_array_equal(R[:, 49 * 256:], 0.0)
    # check_i reports the truth with probability (1 + 2^(-d/20)) / 2, d = distance to rock i
    obs = {n: k for k, n in enumerate(m.obs_names)}
    for i, (pos, good) in enumerate([((0, 3), True), ((2, 0), False), ((6, 6), True), ((4, 2), False)]):
        rx, ry = ROCKS[i]
        d = np.hypot(pos[0] - rx, pos[1] - ry)
        s = rs_index(*pos, good=[i] if good else [])
        want = (1 + 2 ** (-d / 20)) / 2
        truth = obs["ogood" if good else "obad"]
        assert O[act[f"ac{i}"], s, truth] == pytest.approx(want, abs=2e-6), (i, pos)
        assert ns[act[f"ac{i}"], s] == s                           # checking does not move


def test_joint_initial_belief_over_two_variables():
    joint = """<CondProb><Var>pos_0 door_0</Var><Parent>null</Parent>
    <Parameter type="TBL"><Entry><Instance>- -</Instance><ProbTable>0.1 0.2 0.3 0 0 0.4</ProbTable></Entry>
    </Parameter></CondProb>"""
    text = factored()
    start = text.index("<InitialStateBelief>") + len("<InitialStateBelief>")
    end = text.index("</InitialStateBelief>")
    m = read_pomdpx(io.StringIO(text[:start] + joint + text[end:]))
    np.testing.assert_allclose(m.b0, [0.1, 0.2, 0.3, 0, 0, 0.4], rtol=1e-6)


def test_unknown_xml_encoding_is_a_parse_error():
    text = factored().replace('encoding="ISO-8859-1"', 'encoding="x-no-such-codec"')
    with pytest.raises(PomdpParseError, match=r"<stream>:1: unknown encoding .*x-no-such-codec"):
        read_pomdpx(io.BytesIO(text.encode("latin-1")))


def _mutate(rng, data: bytes) -> bytes:
    """One to four random edits: a byte replaced, a run deleted or duplicated, or a
    token that readers must reject inserted."""
    tokens = [b"-1", b"1e400", b"nan", b"\xff", b"encoding='x-bogus'", b"<", b">", b":",
              b"\n", b"0.5", b"uniform", b"identity", b"discount: 2", b"values: cost"]
    b = bytearray(data)
    for _ in range(rng.integers(1, 5)):
        op, i = int(rng.integers(4)), int(rng.integers(len(b)))
        if op == 0:
            b[i] = int(rng.integers(256))
        elif op == 1:
            del b[i:i + int(rng.integers(1, 21))]
        elif op == 2:
            j = int(rng.integers(len(b)))
            b[i:i] = b[j:j + int(rng.integers(1, 21))]
        else:
            b[i:i] = tokens[int(rng.integers(len(tokens)))]
    return bytes(b)


@needs_data
@pytest.mark.parametrize("name", ["Tiger.pomdp", "Tiger.pomdpx"])
def test_mutated_files_raise_only_the_parse_error(name):
    reader = read_pomdpx if name.endswith("x") else read_pomdp
    data = (DATA / name).read_bytes()
    rng = np.random.default_rng(38)
    for k in range(120):
        mutated = _mutate(rng, data)
        try:
            reader(io.BytesIO(mutated))
        except PomdpParseError:
            pass
        except Exception as e:  # noqa: BLE001 - the point of the test
            pytest.fail(f"mutation {k} of {name} raised {type(e).__name__}: {e}")
