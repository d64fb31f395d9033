"""PBVI's NumPy backend (``pbvi(..., backend="numpy")``, :mod:`pomdpjax.solvers.pbvi.host`):
bounds against exact values, the returned policy's guarantees, determinism,
the backend choice, and a fresh ``solve`` process on Tiger."""
from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import pomdpjax
from pomdpjax.models.sparse import to_sparse
from pomdpjax.solvers.pbvi import choose_backend, host, hostmodel, pbvi
from pomdpjax.solvers.vi import exact_value_iteration

REPO = Path(__file__).resolve().parents[1]
DATA = REPO / ".." / "shared" / "data" / "pomdp"
# Tiger's optimal value: pomdpjax's exact (pruned) value iteration brackets it
# in [19.3710, 19.3718]; SARSOP's converged bounds are 19.3711 / 19.3721.
TIGER_VALUE = 19.3714
# SARSOP's bounds after 60 s (REFERENCE.md): lower, upper on V*(b0).
SARSOP_60 = {"Hallway.pomdp": (0.9937, 1.2058), "Hallway2.pomdp": (0.3590, 0.9051)}


@pytest.fixture(scope="module")
def tiger():
    return pomdpjax.make("tiger").as_tabular()


@pytest.fixture(scope="module")
def tiger_run(tiger):
    return pbvi(tiger, 30.0, seed=0, backend="numpy")


def _random_model(seed: int, S: int = 8, A: int = 3, nO: int = 3, gamma: float = 0.95):
    rng = np.random.default_rng(seed)
    T = rng.dirichlet(np.ones(S) * 0.3, size=(A, S))
    Om = rng.dirichlet(np.ones(nO) * 0.5, size=(A, S))
    R = rng.normal(size=(A, S))
    return pomdpjax.tabular_pomdp(T, Om, R, np.full(S, 1.0 / S), gamma), (T, Om, R, gamma)


def _bellman(T, Om, R, gamma, al, B):
    """(H V)(b) for V = max over rows of ``al``, at each row of ``B``, by
    enumerating actions and observations (float64)."""
    out = []
    for b in B:
        out.append(max(R[a] @ b + gamma * sum(np.max(al @ ((b @ T[a]) * Om[a, :, o]))
                                               for o in range(Om.shape[2]))
                       for a in range(T.shape[0])))
    return np.asarray(out)


def test_tiger_bounds_bracket_the_optimal_value(tiger_run, tiger):
    r = tiger_run
    assert r.info["backend"] == "numpy" and r.info["upper_kind"] == "sawtooth"
    assert r.info["compile_s"] == 0.0 and r.info["programs"] == 0
    assert r.lower <= TIGER_VALUE + 5e-4 and r.upper >= TIGER_VALUE - 5e-4
    assert r.upper - r.lower <= 1e-3
    assert abs(r.lower - 19.37) <= 0.01 and abs(r.upper - 19.37) <= 0.01
    hist = np.asarray(r.history)
    assert np.all(np.diff(hist[:, 1]) >= 0.0), "lower bound decreased"
    assert np.all(np.diff(hist[:, 2]) <= 0.0), "upper bound increased"
    assert np.all(hist[:, 1] <= hist[:, 2])
    assert hist[-1, 1] == r.lower and hist[-1, 2] == r.upper


def test_lower_is_the_returned_policys_value(tiger_run, tiger):
    for kind in ("all", "final"):
        r = tiger_run if kind == "all" else pbvi(tiger, 30.0, seed=0, backend="numpy",
                                                policy_vectors="final", upper_bound="fib")
        assert r.lower == pytest.approx(float(r.policy.value(tiger.b0)), abs=1e-5)
        assert r.value == r.lower
    assert tiger_run.info["policy_vectors"] == tiger_run.policy.num_vectors


def test_backup_is_the_exact_backup_at_beliefs(tiger):
    """A host backup at b against the exact horizon-2 vectors has the exact
    horizon-3 value at b, and its vector's value at b is that value."""
    m = host.host_model(tiger)
    p2 = exact_value_iteration(tiger, 2).policy
    p3 = exact_value_iteration(tiger, 3).policy
    vs = host.VectorSet(m, np.asarray(p2.alphas, np.float64), np.asarray(p2.actions))
    p = np.linspace(0.0, 1.0, 41)
    B = np.stack([p, 1.0 - p], axis=1)
    vec, act, val = host.backup(vs, B)
    np.testing.assert_allclose(val, np.asarray(p3.values(B)).max(axis=1), atol=1e-4)
    np.testing.assert_allclose(np.einsum("ms,ms->m", B, vec), val, atol=1e-12)


def test_all_vectors_are_uniformly_improvable():
    """``policy_vectors="all"``: V <= H V at beliefs on and off the belief set
    (H by enumeration), so the greedy policy earns at least V."""
    m, (T, Om, R, gamma) = _random_model(2)
    rng = np.random.default_rng(5)
    B = np.concatenate([rng.dirichlet(np.ones(8) * 0.3, size=200), np.eye(8)])
    r = pbvi(m, 60.0, seed=0, max_beliefs=20, upper_bound="fib", max_sweeps=30,
             backend="numpy")
    al = np.asarray(r.policy.alphas, np.float64)
    assert float(np.max((B @ al.T).max(1) - _bellman(T, Om, R, gamma, al, B))) <= 1e-5


def test_fully_observable_model_with_a_terminal_state_meets_the_mdp_value():
    """With O the identity, V*(b0) is the MDP's value (iterated here); a
    terminal state is worth 0 whatever its transitions."""
    rng = np.random.default_rng(3)
    S, A, g = 5, 2, 0.9
    T = rng.dirichlet(np.ones(S), size=(A, S))
    R = rng.normal(size=(A, S)) * 3
    term = np.zeros(S, bool)
    term[4] = True
    m = pomdpjax.tabular_pomdp(T, np.broadcast_to(np.eye(S), (A, S, S)).copy(), R,
                               np.eye(S)[0], g, terminal=term)
    V = np.zeros(S)
    for _ in range(2000):
        V = np.where(term, 0.0, np.max(R + g * T @ V, axis=0))
    r = pbvi(m, 60.0, seed=0, tol=1e-3, backend="numpy")
    assert r.lower <= V[0] + 1e-4 and r.upper >= V[0] - 1e-4
    assert r.upper - r.lower <= 1e-3 + 1e-9


def test_sawtooth_lies_between_the_lower_bound_and_the_fib(tiger, tiger_run):
    m = host.host_model(tiger)
    saw = host.HostSawtooth(m, host.fib_vectors(m))
    p = np.linspace(0.0, 1.0, 7)
    saw.add(np.stack([p, 1 - p], 1), np.max(saw.q_values(np.stack([p, 1 - p], 1))[0], axis=1))
    for _ in range(30):
        saw.backup_points(np.inf)
    q = np.linspace(0.0, 1.0, 101)
    B = np.stack([q, 1 - q], 1)
    up = saw.values(B)
    low = np.asarray(tiger_run.policy.values(B), np.float64).max(axis=1)
    assert np.all(up >= low - 1e-4)
    assert np.all(up <= (B @ saw.q.T).max(axis=1) + 1e-9)
    assert up[50] < (B[50] @ saw.q.T).max() - 1.0       # the points tighten the FIB at b0


def test_same_seed_same_result(tiger):
    runs = [pbvi(tiger, 60.0, seed=3, tol=0.0, max_sweeps=8, upper_bound="fib",
                 backend="numpy") for _ in range(2)]
    np.testing.assert_array_equal(np.asarray(runs[0].policy.alphas),
                                  np.asarray(runs[1].policy.alphas))
    assert [h[1:] for h in runs[0].history] == [h[1:] for h in runs[1].history]


def test_backend_choice_and_bad_settings(tiger):
    assert choose_backend(tiger, "auto") == "numpy"
    assert pbvi(tiger, 30.0, max_sweeps=1).info["backend"] == "numpy"
    big, _ = _random_model(0, S=host.AUTO_MAX_SIZE // 16 + 1, A=2, nO=8)    # S A O above it
    assert choose_backend(big, "auto") == "xla"
    assert choose_backend(big, "numpy") == "numpy"
    sparse = to_sparse(tiger)                     # successor lists: the host path takes them
    assert choose_backend(sparse, "auto") == "numpy"
    assert pbvi(sparse, 30.0, max_sweeps=1).info["backend"] == "numpy"
    assert choose_backend(tiger, "auto", sparse_beliefs=False) == "xla"
    assert choose_backend(tiger, "xla") == "xla"
    with pytest.raises(ValueError, match="backend"):
        pbvi(tiger, 1.0, backend="gpu")
    with pytest.raises(TypeError, match="tabular"):
        pbvi(object(), 1.0, backend="numpy")
    with pytest.raises(ValueError, match="optimize_programs"):
        pbvi(tiger, 1.0, backend="numpy", optimize_programs=True)
    from pomdpjax.cli.solve import solve

    r = solve(tiger, "pbvi", backend="numpy", time_limit=5.0)
    assert r.info["backend"] == "numpy"
    with pytest.raises(ValueError, match="backend"):
        solve(tiger, "pbvi", backend="jax")


def test_numpy_backend_refuses_a_model_past_its_size(tiger, monkeypatch):
    monkeypatch.setattr(hostmodel, "HOST_MAX_ELEMENTS", 4)
    assert choose_backend(tiger, "auto") == "xla"
    with pytest.raises(ValueError, match="HOST_MAX_ELEMENTS"):
        pbvi(tiger, 1.0, backend="numpy")


def _sparse_model(seed: int, S: int = 160, A: int = 3, nO: int = 12, K: int = 3):
    """A random model of ``S`` states whose rows have ``K`` successors and
    whose states emit at most 2 of ``nO`` observations (the sparse form's)."""
    rng = np.random.default_rng(seed)
    T = np.zeros((A, S, S))
    for a in range(A):
        for s in range(S):
            T[a, s, rng.choice(S, K, replace=False)] = rng.dirichlet(np.ones(K))
    Om = np.zeros((A, S, nO))
    for a in range(A):
        for s in range(S):
            Om[a, s, rng.choice(nO, 2, replace=False)] = rng.dirichlet(np.ones(2))
    R = rng.normal(size=(A, S))
    b0 = np.zeros(S)
    b0[:4] = 0.25
    return pomdpjax.tabular_pomdp(T, Om, R, b0, 0.95)


def test_sparse_form_computes_what_the_dense_form_does(monkeypatch):
    """The sparse form (CSR and successor lists) against the dense form of the
    same model: the MDP-started FIB, the blind vectors, the lookahead and
    backups at random beliefs (vectors, actions, values), and the sawtooth's
    successors; a model of successor lists takes the same form."""
    model = _sparse_model(0)
    sp_m = host.host_model(model)
    with_csr = dataclasses.replace(sp_m, succ=None, obs=None)
    monkeypatch.setattr(hostmodel, "SPARSE_MIN_STATES", 10**9)
    dn_m = host.host_model(model)
    assert sp_m.sparse and sp_m.succ is not None and not dn_m.sparse
    assert host.host_model(to_sparse(model)).sparse is False      # (min states patched)
    monkeypatch.undo()
    assert host.host_model(to_sparse(model)).sparse
    q = host.fib_vectors(dn_m)
    for m in (sp_m, with_csr):
        np.testing.assert_allclose(host.fib_vectors(m), q, atol=1e-7)
        np.testing.assert_allclose(host.blind_vectors(m), host.blind_vectors(dn_m), atol=1e-7)
        assert host.lookahead(m, q, m.b0) == pytest.approx(host.lookahead(dn_m, q, dn_m.b0))
    rng = np.random.default_rng(1)
    B = np.zeros((40, 160))
    for i in range(40):
        B[i, rng.choice(160, 6, replace=False)] = rng.dirichlet(np.ones(6))
    al = rng.normal(size=(25, 160))
    outs = [host.backup(host.VectorSet(m, al, np.zeros(25, np.int32)), B)
            for m in (dn_m, sp_m, with_csr)]
    for vec, act, val in outs[1:]:
        np.testing.assert_array_equal(act, outs[0][1])
        np.testing.assert_allclose(vec, outs[0][0], atol=1e-9)
        np.testing.assert_allclose(val, outs[0][2], atol=1e-9)
    np.testing.assert_allclose(sp_m.sparse_successors(B).toarray().reshape(40, 3, 12, 160),
                               dn_m.successors(B), atol=1e-12)


def test_row_keys_equal_rows_equal_keys():
    rng = np.random.default_rng(0)
    a = rng.normal(size=(300, 37))
    a[7], a[9] = a[3], 0.0
    b = a.copy()
    b[9] = -0.0                                    # -0.0 and 0.0: the same row
    b[11, 5] = np.nextafter(b[11, 5], np.inf)      # one ulp apart: another row
    ka, kb = host.row_keys(a), host.row_keys(b)
    assert ka[7] == ka[3] and ka[9] == kb[9] and ka[11] != kb[11]
    assert len({k.tobytes() for k in ka}) == 299
    np.testing.assert_array_equal(host.new_rows(ka[:5], kb), np.r_[5:7, 8:300])


@pytest.mark.parametrize("name, sarsop", [("TagAvoid.pomdp", (-6.2007, -1.9537)),
                                          ("RockSample_7_8.pomdpx", (21.1127, 24.6137))])
def test_sparse_files_take_the_host_path(name, sarsop):
    """TagAvoid (870 states) and RockSample_7_8 (12,545) go to the host path's
    sparse form under ``auto``; a sweep gives bounds consistent with SARSOP's
    60 s bounds and a lower bound that is the policy's value."""
    path = DATA / name
    if not path.exists():
        pytest.skip(f"{path} absent (the shared data folder)")
    from pomdpjax.cli.common import load_model

    m, _ = load_model(str(path), False)
    assert choose_backend(m, "auto") == "numpy" and host.host_model(m).sparse
    r = pbvi(m, 1e6, seed=0, max_sweeps=1)
    lo, up = sarsop
    assert r.info["backend"] == "numpy" and r.info["programs"] == 0
    assert r.lower <= up and r.upper >= lo and r.lower <= r.upper
    assert r.lower == pytest.approx(float(r.policy.value(m.b0)), abs=1e-4)


@pytest.mark.parametrize("name", sorted(SARSOP_60))
def test_hallway_files(name):
    path = DATA / name
    if not path.exists():
        pytest.skip(f"{path} absent (the shared data folder)")
    from pomdpjax.cli.common import load_model

    m, _ = load_model(str(path), False)
    r = pbvi(m, 1e6, seed=0, max_sweeps=3, backend="numpy")
    lo, up = SARSOP_60[name]
    assert r.lower <= r.upper
    assert r.lower <= up and r.upper >= lo
    assert r.lower == pytest.approx(float(r.policy.value(m.b0)), abs=1e-5)
    assert r.iterations == 3
    hist = np.asarray(r.history)
    assert np.all(np.diff(hist[:, 1]) >= 0.0) and np.all(np.diff(hist[:, 2]) <= 0.0)


def test_fresh_solve_process_on_tiger(tmp_path):
    """``python -m pomdpjax solve Tiger.pomdp --json`` in a fresh process, empty
    compilation cache: both bounds at Tiger's value, on the host path."""
    path = DATA / "Tiger.pomdp"
    target = str(path) if path.exists() else "tiger"
    env = dict(os.environ)
    env["XLA_FLAGS"] = os.environ.get("TEST_SUBPROCESS_XLA_FLAGS", "")
    env["POMDPJAX_CACHE_DIR"] = str(tmp_path)
    out = subprocess.run([sys.executable, "-m", "pomdpjax", "solve", target, "--json"], env=env,
                         capture_output=True, text=True, timeout=240, cwd=REPO)
    assert out.returncode == 0, out.stderr
    d = json.loads(out.stdout)
    assert d["backend"] == "numpy" and d["programs"] == 0 and d["compile_s"] == 0.0
    assert abs(d["lower"] - 19.37) <= 0.01 and abs(d["upper"] - 19.37) <= 0.01
    assert d["lower"] <= d["upper"]
