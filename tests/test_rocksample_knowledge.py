"""RockSample's optional tree-search knowledge: the history-statistics agent model
and Silver & Veness's preferred actions / smart rollout."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import pomdpjax as pj
from pomdpjax.envs import rocksample as rs
from pomdpjax.solvers.tree import rollout


@pytest.fixture(scope="module")
def models():
    model = pj.make("rocksample-7-8", legal_moves_only=True)
    return model, rs.with_knowledge(model)


def _state(agent, pos, rocks, count=None, measured=None, collected=None):
    k = agent.base.num_rocks
    z = np.zeros(k, np.int32)
    base = rs.RockSampleState(jnp.asarray(pos, jnp.int32), jnp.asarray(rocks, bool), jnp.asarray(False))
    return rs.KnowledgeState(base, jnp.asarray(z if count is None else count, jnp.int32),
                             jnp.asarray(z if measured is None else measured, jnp.int32),
                             jnp.asarray(np.zeros(k, bool) if collected is None else collected, bool))


def test_step_matches_base_and_tracks_history(models):
    model, agent = models
    s = agent.init_state(jax.random.key(1))
    for i, a in enumerate([rs.CHECK_0 + 2, rs.EAST, rs.CHECK_0 + 2, rs.SOUTH]):
        k = jax.random.key(10 + i)
        out = agent.step(k, s, a)
        ref = model.step(k, s.base, a)
        assert int(out.observation) == int(ref.observation)
        assert float(out.reward) == float(ref.reward)
        np.testing.assert_array_equal(out.next_state.base.position, ref.next_state.position)
        if a >= rs.CHECK_0:
            d = 1 if int(out.observation) == rs.OBS_GOOD else -1
            assert int(out.next_state.count[a - rs.CHECK_0]) == int(s.count[a - rs.CHECK_0]) + d
            assert int(out.next_state.measured[a - rs.CHECK_0]) == int(s.measured[a - rs.CHECK_0]) + 1
        else:
            np.testing.assert_array_equal(out.next_state.count, s.count)
        s = out.next_state
    # sampling on rock 0 marks it collected (whatever its value)
    pos0 = np.asarray(model.rock_positions[0])
    s = _state(agent, pos0, np.zeros(8, bool))
    out = agent.step(jax.random.key(0), s, rs.SAMPLE)
    assert bool(out.next_state.collected[0]) and not bool(out.next_state.collected[1:].any())


def test_preferred_actions(models):
    model, agent = models
    k = agent.base.num_rocks
    start = np.asarray(model.start)
    # nothing known: moves towards rocks (never off-grid west at x=0), all checks, no SAMPLE
    p = np.asarray(rs.preferred_actions(agent, _state(agent, start, np.ones(k, bool))))
    assert not p[rs.SAMPLE] and p[rs.CHECK_0:].all() and not p[rs.WEST]
    # on rock 0 rated good and not collected: SAMPLE only
    pos0 = np.asarray(model.rock_positions[0])
    c = np.zeros(k, np.int32); c[0] = 1
    p = np.asarray(rs.preferred_actions(agent, _state(agent, pos0, np.ones(k, bool), count=c)))
    assert p.sum() == 1 and p[rs.SAMPLE]
    # collected: not sampled again
    col = np.zeros(k, bool); col[0] = True
    p = np.asarray(rs.preferred_actions(agent, _state(agent, pos0, np.ones(k, bool), count=c, collected=col)))
    assert not p[rs.SAMPLE] and not p[rs.CHECK_0]
    # every rock rated bad: EAST only
    p = np.asarray(rs.preferred_actions(agent, _state(agent, start, np.ones(k, bool), count=-np.ones(k, np.int32))))
    assert p.sum() == 1 and p[rs.EAST]


def test_smart_rollout_hand_value(models):
    """All rocks rated bad, rover at the start (x=0): the smart rollout walks east and
    exits on its 7th move, so its return is 10 γ^6 exactly."""
    model, agent = models
    k = agent.base.num_rocks
    s = _state(agent, np.asarray(model.start), np.ones(k, bool), count=-np.ones(k, np.int32))
    v = rollout(jax.random.key(0), agent, s, 30, 0.95, rs.smart_rollout(agent))
    assert float(v) == pytest.approx(10 * 0.95 ** (model.size - 1 - int(model.start[0])), rel=1e-5)
