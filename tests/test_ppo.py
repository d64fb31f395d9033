"""Recurrent PPO (pomdpjax.solvers.ppo): GAE and the clipped loss against hand
values, GRU resets at episode starts, the policy features against the wrappers',
save/load, config errors, and a short Tiger training run evaluated as a Planner."""
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import pomdpjax as pj
from pomdpjax import rl
from pomdpjax.solvers import ppo
from pomdpjax.solvers.ppo import nets
from pomdpjax.solvers.ppo import loop as ppo_train

SHORT = ppo.PPOConfig(total_steps=40 * 64 * 16, num_envs=64, num_steps=16, update_epochs=2,
                      num_minibatches=2, hidden=32, lr=3e-3)


def test_gae_matches_a_hand_written_loop():
    rng = np.random.default_rng(0)
    T, N, gamma, lam = 7, 3, 0.9, 0.8
    r = rng.normal(size=(T, N)).astype(np.float32)
    v = rng.normal(size=(T, N)).astype(np.float32)
    d = rng.random((T, N)) < 0.3
    last = rng.normal(size=N).astype(np.float32)
    adv, tgt = ppo.gae(jnp.asarray(r), jnp.asarray(v), jnp.asarray(d), jnp.asarray(last), gamma, lam)
    want = np.zeros((T, N))
    for n in range(N):
        acc = 0.0
        for t in reversed(range(T)):
            nv = last[n] if t == T - 1 else v[t + 1, n]
            nd = 0.0 if d[t, n] else 1.0
            acc = r[t, n] + gamma * nv * nd - v[t, n] + gamma * lam * nd * acc
            want[t, n] = acc
    np.testing.assert_allclose(adv, want, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(tgt, want + v, rtol=1e-5, atol=1e-5)


def _constant_net(probs, value):
    """Params whose logits are log(probs) and whose value is ``value`` at every step."""
    p = nets.init(jax.random.key(0), 2, len(probs), 4)
    p = jax.tree_util.tree_map(jnp.zeros_like, p)
    p["actor"]["b2"] = jnp.log(jnp.asarray(probs, jnp.float32))
    p["critic"]["b2"] = jnp.asarray([value], jnp.float32)
    return p


def test_clipped_loss_against_hand_values():
    params = _constant_net([0.8, 0.2], 1.0)
    # sample 0: ratio 0.8/0.5 = 1.6, advantage +1 -> clipped 1.2; sample 1: ratio
    # 0.2/0.4 = 0.5, advantage -1 -> min(-0.5, -0.8) = -0.8 (raw advantages 3, 1
    # normalize to +1, -1).
    batch = ppo.Batch(h0=jnp.zeros((2, 4)), x=jnp.zeros((1, 2, 2)), start=jnp.ones((1, 2), bool),
                      action=jnp.array([[0, 1]], jnp.int32),
                      logp=jnp.log(jnp.array([[0.5, 0.4]], jnp.float32)),
                      value=jnp.array([[0.5, 1.5]]), advantage=jnp.array([[3.0, 1.0]]),
                      target=jnp.array([[2.0, 0.0]]))
    loss, aux = ppo.ppo_loss(params, batch, clip_eps=0.2, vf_coef=0.5, ent_coef=0.01)
    actor = -(1.2 + -0.8) / 2
    value = 0.5 * 1.69            # v_clip 0.7 and 1.3: both clipped errors are 1.3^2 > 1^2
    entropy = -(0.8 * math.log(0.8) + 0.2 * math.log(0.2))
    assert float(aux["actor"]) == pytest.approx(actor, abs=1e-5)
    assert float(aux["value"]) == pytest.approx(value, abs=1e-5)
    assert float(aux["entropy"]) == pytest.approx(entropy, abs=1e-5)
    assert float(aux["clip_frac"]) == 1.0
    kl = np.mean([1.6 - 1 - math.log(1.6), 0.5 - 1 - math.log(0.5)])
    assert float(aux["approx_kl"]) == pytest.approx(kl, abs=1e-5)
    assert float(loss) == pytest.approx(actor + 0.5 * value - 0.01 * entropy, abs=1e-5)


def test_gru_resets_hidden_state_at_episode_starts():
    p = nets.init(jax.random.key(1), 5, 3, 8)
    xs = jax.random.normal(jax.random.key(2), (6, 2, 5))
    h0 = jax.random.normal(jax.random.key(3), (2, 8))
    starts = jnp.zeros((6, 2), bool).at[3, 0].set(True).at[0, 1].set(True)
    _, logits, values = nets.unroll(p, h0, xs, starts)
    # env 0 restarts at t = 3: from there it matches a fresh unroll of xs[3:]
    _, l_fresh, v_fresh = nets.unroll(p, jnp.zeros((1, 8)), xs[3:, :1], starts[3:, :1])
    np.testing.assert_allclose(logits[3:, 0], l_fresh[:, 0], atol=1e-6)
    np.testing.assert_allclose(values[3:, 0], v_fresh[:, 0], atol=1e-6)
    # env 1 starts at t = 0: its h0 is ignored
    _, l_zero, _ = nets.unroll(p, jnp.zeros((2, 8)), xs, starts)
    np.testing.assert_allclose(logits[:, 1], l_zero[:, 1], atol=1e-6)
    # without the reset the hidden state carries over (the test can fail)
    assert not np.allclose(logits[3:, 0], nets.unroll(p, h0, xs, jnp.zeros((6, 2), bool))[1][3:, 0])


def test_rollout_start_flags_follow_dones_and_the_first_step_feature():
    cfg = ppo.PPOConfig(total_steps=4 * 12, num_envs=4, num_steps=12, num_minibatches=2,
                        max_episode_steps=5, hidden=8)
    env = ppo.policy_env(rl.make("tiger"), cfg.max_episode_steps)
    model = env.default_params
    d, a = ppo.env_sizes(env, model)
    params = nets.init(jax.random.key(0), d, a, cfg.hidden)
    x, s = jax.vmap(env.reset, in_axes=(0, None))(jax.random.split(jax.random.key(1), 4), model)
    z = jnp.zeros(4)
    r = ppo_train._Runner(params, (), s, x, jnp.ones(4, bool), jnp.zeros((4, 8)), z, z,
                          jnp.zeros(4, jnp.int32))
    _, ((xs, starts, _, _, _, _, dones), stats) = ppo_train._rollout(env, model, cfg, 0.95, r,
                                                                     jax.random.key(2))
    np.testing.assert_array_equal(starts[1:], dones[:-1])       # a done starts the next step
    np.testing.assert_array_equal(xs[..., -1] == 1.0, starts)     # the wrapper's first-step flag
    assert np.asarray(dones).sum(0).tolist() == [2, 2, 2, 2]      # 12 steps of 5-step episodes


def test_policy_features_match_the_wrapped_environment():
    model = pj.make("rocksample-7-8")
    base = rl.GymEnv(model)
    wrapped = rl.PrevActionObservation(rl.FlattenObservation(base))
    k = jax.random.key(4)
    o_w, s_w = wrapped.reset(k, model)
    np.testing.assert_array_equal(
        o_w, ppo.policy_features(model, ppo.null_observation(model), 0, True))
    _, s_b = base.reset(k, model)
    for t, a in enumerate([4, 1, 5, 2]):
        kt = jax.random.fold_in(k, t)
        o_w, s_w, *_ = wrapped.step(kt, s_w, a, model)
        o_b, s_b, *_ = base.step(kt, s_b, a, model)
        np.testing.assert_array_equal(o_w, ppo.policy_features(model, o_b, a, False))


def test_config_errors_name_the_key():
    with pytest.raises(ValueError, match=r"unknown PPOConfig key 'num_env' \(did you mean 'num_envs'"):
        ppo.ppo_config({"num_env": 8})
    with pytest.raises(ValueError, match="multiple of num_minibatches"):
        ppo.PPOConfig(num_envs=6, num_minibatches=4)
    with pytest.raises(ValueError, match="num_steps must be a positive int"):
        ppo.PPOConfig(num_steps=0)
    assert ppo.ppo_config(hidden=16).hidden == 16


def test_save_load_round_trip_and_bad_files(tmp_path):
    p = nets.init(jax.random.key(0), 6, 3, 8)
    path = tmp_path / "p.npz"
    ppo.save_params(path, p, {"env": "tiger"})
    q, meta = ppo.load_params(path)
    assert meta == {"env": "tiger"}
    jax.tree_util.tree_map(np.testing.assert_array_equal, p, q)
    np.savez(tmp_path / "other.npz", a=np.zeros(3))
    with pytest.raises(ValueError, match="is not a PPO params file"):
        ppo.load_params(tmp_path / "other.npz")
    with pytest.raises(ValueError, match="3 actions but the model has 13"):
        ppo.ppo_planner(q).init(None, pj.make("rocksample-7-8"), None)
    with pytest.raises(ValueError, match="3 actions but the model has 13"):
        pj.make_solver("ppo", pj.make("rocksample-7-8"), {"params_file": str(path)})


@pytest.fixture(scope="module")
def tiger_run():
    env = rl.make("tiger")
    params, metrics = ppo.train(jax.random.key(0), env, SHORT)
    return env, params, metrics


def test_training_is_deterministic_and_learns_tiger(tiger_run):
    env, params, metrics = tiger_run
    again, _ = ppo.train(jax.random.key(0), env, SHORT)
    jax.tree_util.tree_map(np.testing.assert_array_equal, params, again)
    assert metrics["env_steps"][-1] == SHORT.num_updates * 64 * 16
    ret = metrics["mean_return"][~np.isnan(metrics["mean_return"])]
    assert ret[0] < -300.0                   # near-uniform at first: opening is costly
    assert ret[-1] > ret[0] + 250.0


def test_trained_planner_runs_in_evaluate(tiger_run, tmp_path):
    env, params, _ = tiger_run
    tiger = env.default_params
    b0 = pj.Histogram.from_model(tiger)
    res = pj.evaluate(jax.random.key(1), tiger, tiger, b0, ppo.ppo_planner(params),
                      num_episodes=64, max_steps=100)
    rnd = pj.evaluate(jax.random.key(1), tiger, tiger, b0, pj.random_policy(),
                      num_episodes=64, max_steps=100)
    assert rnd.summary["mean_discounted_return"] < -300.0
    assert res.summary["mean_discounted_return"] > -60.0
    path = tmp_path / "tiger.npz"
    ppo.save_params(path, params)
    planner = pj.make_solver("ppo", tiger, {"params_file": str(path)})
    again = pj.evaluate(jax.random.key(1), tiger, tiger, b0, planner, num_episodes=64, max_steps=100)
    np.testing.assert_array_equal(again.discounted_returns, res.discounted_returns)


def test_eval_command_runs_a_saved_policy(tiger_run, tmp_path, capsys):
    import json

    from pomdpjax import cli

    path = tmp_path / "tiger.npz"
    ppo.save_params(path, tiger_run[1])
    job = ["eval", "--env", "tiger", "--solver", "ppo", "--episodes", "8", "--max-steps", "20",
           "--json", "--quiet", "--no-cache", "--devices", "1"]
    assert cli.main([*job, "--params-file", str(path)]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["solver"] == "ppo" and res["episodes"] == 8
    assert res["settings"]["params_file"] == str(path)
    with pytest.raises(ValueError, match="ppo needs params_file"):
        pj.make_solver("ppo", tiger_run[0].default_params, {})
