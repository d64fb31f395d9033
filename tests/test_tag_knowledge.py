"""Tag's optional tree-search knowledge: map distances and the chase rollout."""
import jax
import jax.numpy as jnp
import numpy as np

import pomdpjax as pj
from pomdpjax.envs import tag


def test_distances_are_a_metric_on_the_map():
    d = tag.DISTANCES
    assert (d >= 0).all() and (np.diag(d) == 0).all()
    np.testing.assert_array_equal(d, d.T)
    for c in range(tag.NUM_CELLS):
        for n in tag.NEIGHBORS[c]:
            assert d[c, n] == (0 if n == c else 1)
    # corner 0 (col 0, row 0) to the top of the column, cell 28 (col 7, row 4): 7 + 4 moves
    assert d[0, 28] == 11


def test_chase_rollout_moves_closer_or_tags():
    model = pj.make("tag")
    pol = jax.jit(tag.chase_rollout(model))
    keys = jax.random.split(jax.random.key(0), 20)
    for r, o in [(0, 3), (14, 27), (9, 0), (21, 21)]:
        s = tag.TagState(jnp.int32(r), jnp.int32(o), jnp.asarray(False))
        for k in keys:
            a = int(pol(k, s))
            if r == o:
                assert a == tag.TAG
            else:
                assert a < tag.TAG and tag.DISTANCES[tag.NEIGHBORS[r, a], o] < tag.DISTANCES[r, o]


def test_reinvigorate_moves_the_opponent_one_step_consistently():
    """Every reinvigorated particle agrees with the observation (the opponent is off
    the robot's cell unless seen), moves the opponent at most one step, and every
    allowed destination occurs."""
    f = jax.jit(jax.vmap(tag.reinvigorate, in_axes=(0, None, None, None)))
    keys = jax.random.split(jax.random.key(3), 400)
    for r, o in [(0, 1), (14, 15), (27, 26), (5, 20), (9, 19)]:
        s = tag.TagState(jnp.int32(r), jnp.int32(o), jnp.asarray(False))
        out = f(keys, s, jnp.int32(tag.NORTH), jnp.int32(r))
        opp = np.asarray(out.opponent)
        np.testing.assert_array_equal(out.robot, r)
        assert not np.asarray(out.tagged).any()
        allowed = ({o} | set(tag.NEIGHBORS[o].tolist())) - {r}
        assert set(opp.tolist()) == allowed, (r, o, sorted(set(opp.tolist())), sorted(allowed))
    # seen: the opponent stays on the robot's cell
    s = tag.TagState(jnp.int32(12), jnp.int32(12), jnp.asarray(False))
    out = f(keys[:8], s, jnp.int32(tag.EAST), jnp.int32(tag.SEEN))
    np.testing.assert_array_equal(out.opponent, 12)


def test_registered_tag_belief_reinvigorates():
    b = pj.make_belief("tag", jax.random.key(0), pj.make("tag"))
    assert b.num_particles == 1000 and b.reinvigorate is tag.reinvigorate
