"""SARSOP .policy files: reading both vector forms, exact round trips, errors."""
from __future__ import annotations

import io

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from pomdpjax.models.io import PomdpParseError, read_policy, write_policy

# the layout pomdpsol writes (dense and sparse vectors, trailing spaces)
SARSOP_STYLE = """<?xml version="1.0" encoding="ISO-8859-1"?>
<Policy version="0.1" type="value" model="Tiger.pomdp" xmlns:xsi="http://www.w3.org/2001/XMLSchema-instance" xsi:noNamespaceSchemaLocation="policyx.xsd">
<AlphaVector vectorLength="2" numObsValue="1" numVectors="3">
<Vector action="0" obsValue="0">19.3711 19.3711 </Vector>
<Vector action="1" obsValue="0">-81.5975 28.4025 </Vector>
<SparseVector action="2" obsValue="0"><Entry>0 28.4025</Entry><Entry>1 -81.5975</Entry></SparseVector>
</AlphaVector>
</Policy>
"""


def test_reads_dense_and_sparse_vectors():
    alphas, actions = read_policy(io.StringIO(SARSOP_STYLE))
    assert alphas.dtype == np.float32 and actions.dtype == np.int32
    np.testing.assert_allclose(alphas, [[19.3711, 19.3711], [-81.5975, 28.4025], [28.4025, -81.5975]],
                               rtol=1e-6)
    assert actions.tolist() == [0, 1, 2]
    _, _, ov = read_policy(io.StringIO(SARSOP_STYLE), return_obs_values=True)
    assert ov.tolist() == [0, 0, 0]
    # the policy's choice at a belief: argmax of alpha . b
    b = np.array([0.02, 0.98], np.float32)
    assert actions[np.argmax(alphas @ b)] == 1


@settings(max_examples=20, deadline=None)
@given(alphas=hnp.arrays(np.float32, st.tuples(st.integers(1, 6), st.integers(1, 5)),
                         elements=st.floats(width=32, allow_nan=False, allow_infinity=False)),
       data=st.data())
def test_round_trip_is_exact(alphas, data):
    n = alphas.shape[0]
    actions = np.array(data.draw(st.lists(st.integers(0, 12), min_size=n, max_size=n)), np.int32)
    obs = np.array(data.draw(st.lists(st.integers(0, 3), min_size=n, max_size=n)), np.int32)
    buf = io.StringIO()
    write_policy(buf, alphas, actions, obs, model="a<b>&.pomdp")
    a2, act2, obs2 = read_policy(io.StringIO(buf.getvalue()), return_obs_values=True)
    np.testing.assert_array_equal(a2, alphas)
    np.testing.assert_array_equal(act2, actions)
    np.testing.assert_array_equal(obs2, obs)


def test_round_trip_through_a_file(tmp_path):
    p = tmp_path / "out.policy"
    alphas = np.array([[1.5, -2.25, 0.1]], np.float32)
    write_policy(p, alphas, np.array([4]))
    a, act = read_policy(p)
    np.testing.assert_array_equal(a, alphas)
    assert act.tolist() == [4]


@pytest.mark.parametrize("edit, line, pattern", [
    (("19.3711 19.3711 ", "19.3711 "), 4, r"<Vector> holds 1 numbers: expected vectorLength=2"),
    (('numVectors="3"', 'numVectors="4"'), 3, r"numVectors=4 but the file holds 3 vectors"),
    (('action="1" ', ''), 5, r"<Vector> needs a action attribute"),
    (('action="1"', 'action="x"'), 5, r"action='x': expected an integer >= 0"),
    (("<Entry>1 -81.5975</Entry>", "<Entry>2 -81.5975</Entry>"), 6, r"<Entry> index 2: expected \[0, 2\)"),
    (("28.4025 </Vector>", "28.4o25 </Vector>"), 5, r"<Vector>: expected numbers"),
    (("</AlphaVector>", "</AlphaVectr>"), 7, r"not well-formed XML"),
    (("<Policy ", "<Polic "), None, r"not well-formed XML|expected a <Policy> root"),
])
def test_malformed_policy_names_line_and_expectation(edit, line, pattern):
    text = SARSOP_STYLE.replace(*edit)
    with pytest.raises(PomdpParseError, match=pattern) as e:
        read_policy(io.StringIO(text))
    if line is not None:
        assert e.value.line == line, str(e.value)


def test_write_policy_checks_its_arguments():
    with pytest.raises(ValueError, match=r"alphas must have shape \[N, L\]"):
        write_policy(io.StringIO(), np.zeros(3), np.zeros(3, int))
    with pytest.raises(ValueError, match=r"actions must be integers of shape \[N=2\]"):
        write_policy(io.StringIO(), np.zeros((2, 3)), np.zeros(3, int))
    with pytest.raises(ValueError, match=r"alphas\[1, 0\] is nan"):
        write_policy(io.StringIO(), np.array([[0.0], [np.nan]]), np.zeros(2, int))
