"""The PBVI driver: settings, set-up, and the loop of expansions and sweeps."""
from __future__ import annotations

import math
from contextlib import contextmanager
from typing import Any, Iterator

import jax
import numpy as np

from pomdpjax.pytree import device_array
from pomdpjax.solvers.alpha import (AlphaVectorPolicy, OfflineResult, SolveClock,
                                    check_discount, check_time_limit, linear_model)
from pomdpjax.solvers.pbvi.bounds import (MAX_CORNER_STATES, UPPER_START_S,
                                          auto_upper_bound, blind_lower_bound, lookahead_upper,
                                          sequential_upper, tighten_upper, upper_k)
from pomdpjax.solvers.pbvi.compiles import CompileCount
from pomdpjax.solvers.pbvi.buffers import (VectorArchive, belief_buffer, capacity, dedupe,
                                           pad_set, split_key, support_buffer, transpose,
                                           zero_rows)
from pomdpjax.solvers.pbvi.expansion import (default_max_beliefs, exploration_settings,
                                             initial_beliefs, keys_to_int, lower_support,
                                             max_pred_support, obs_bucket, simulate_beliefs,
                                             support_bucket, widths_and_keys)
from pomdpjax.solvers.pbvi.structure import (observations_per_state, transition_groups,
                                             with_predecessor_lists, with_successor_lists)
from pomdpjax.solvers.pbvi.sweep import (host_rows, perseus_sweep, sweep_rows, sweep_set,
                                         trajectory_backup)
from pomdpjax.solvers.qmdp import fast_informed_bound
from pomdpjax.solvers.sawtooth import UpperPoints


def pbvi(model: Any, time_limit: float = 10.0, *, seed: int = 0, max_beliefs: int | None = None,
         num_trajectories: int | None = None, depth: int | None = None,
         sweeps_per_expansion: int | str | None = None,
         batch: int = 32, trajectory_backups: bool = True, keep_all_vectors: bool = False,
         policy_vectors: str = "all",
         sparse_beliefs: bool = True, sparse_observations: bool = True,
         sparse_transitions: bool = True,
         eps_random: float = 0.05, p_upper: float | None = None,
         root_children: bool = True, corner_beliefs: bool | None = None,
         upper_bound: str = "auto",
         upper_share: float = 0.2, upper_trajectories: int = 4,
         target_lower: float | None = None, optimize_programs: bool | str = "auto",
         tol: float = 1e-4, max_sweeps: int = 100_000, verbose: bool = False,
         backend: str = "auto") -> OfflineResult:
    """Point-based value iteration within a time limit.

    (Long for its docstring, the reference of every setting; the body is the
    loop of the algorithm, its steps the methods of :class:`Run`.)

    Args:
      model: a tabular model (dense or sparse).
      time_limit: seconds of solving (> 0), compilation excluded: the run
        stops once its wall time less the time spent compiling
        (:class:`~pomdpjax.solvers.alpha.SolveClock`, reported as
        ``info["compile_s"]``) reaches it, so a limit buys the same work on a
        first call as on a warm one. The clock is read after each phase of an
        iteration (the expansion's simulation, the trajectory backup, the
        sawtooth round, the sweep), so a run overshoots the limit by at most
        one phase, less than one iteration, plus whatever that phase compiles.
        The first iteration always runs whole: a result has at least one
        sweep. ``wall_s`` and the history's seconds are wall time,
        compilation included.
      seed: seeds the belief-expansion simulation (same seed, same belief set).
      max_beliefs: cap on ``|B|`` (default :func:`default_max_beliefs`).
      num_trajectories: trajectories per expansion (default
        :func:`default_exploration`: 24 where every state emits few
        observations, as in TagAvoid, 8 otherwise); depth: their length
        (default ``min(100, 1.5 / (1 - g))`` where every state emits few
        observations, ``min(100, 2 / (1 - g))`` otherwise).
      sweeps_per_expansion: Perseus sweeps of the whole set per expansion (an
        expansion is followed by one sweep; the others sweep the set alone).
        ``"auto"``: 2, dropping to 1 for the rest of the run after the first
        sweep alone that leaves the lower bound at ``b0`` unchanged (within
        ``tol (1 - g)``). ``None`` (default): :func:`default_exploration`'s,
        ``"auto"`` where every state emits few observations (TagAvoid), 1
        otherwise: sweeps alone move TagAvoid's bound, so a second sweep
        brings its bounds sooner, and never RockSample_7_8's, where a second
        sweep only delays the next expansion (chosen by measurement on both,
        ``benchmarks/offline.py``).
      batch: beliefs backed up at once inside a sweep (larger: fewer steps, more
        redundant vectors).
      trajectory_backups: after each expansion, back up the new trajectories'
        beliefs from their last step to their first (carries value back along a
        whole trajectory at once), then ``b0`` (unless it is wider than the
        support), before the Perseus sweep. ``b0`` is backed up in the pass
        rather than left to the sweep after it: its new vector raises the bound
        at ``b0`` a sweep earlier, which brings RockSample_7_8's first bounds
        slightly sooner and leaves Hallway, Hallway2 and TagAvoid (whose ``b0``
        is wide) unchanged.
      sparse_beliefs: score vectors only on the supports of the beliefs and of
        their predictions (exact, and ``S / support`` times cheaper where beliefs
        are concentrated, as in RockSample or Tag). The support is one static
        size, chosen from the beliefs' widths by :func:`lower_support`; the few
        beliefs wider than it (TagAvoid's uniform ``b0``) are scored densely in
        the sweeps and left out of the trajectory backups.
        ``sparse_observations`` also turns on building vectors from each state's
        own observations (:func:`observations_per_state`).
      sparse_observations: score, for each belief and action, only the
        observations of non-zero probability when every belief of a batch has at
        most ``k`` of them (``k`` the 90th percentile of the counts seen along the
        expansion trajectories, rounded up to a power of two; exact, and
        ``O / k`` times cheaper where observations are nearly deterministic, as
        in TagAvoid); off when ``k`` would exceed ``O / 2``.
      sparse_transitions: solve a dense model whose rows of ``T`` have few
        non-zero entries (at most ``S / 16``, and ``S >= 256``) as successor lists
        (:func:`~pomdpjax.models.to_sparse`; TagAvoid: 5 of 870): the same
        vectors up to round-off, and prediction and expectation cost ``O(S K)``
        instead of ``O(S^2)`` (on TagAvoid, a large share of an expansion and
        its sweep).
      keep_all_vectors: back up against every vector ever built instead of only
        the sweep's winners (a higher bound per sweep, slower sweeps: the slower
        sweeps outweigh the gain on RockSample_7_8 and, by far, on Hallway, and
        TagAvoid reaches its bounds as soon either way; hence off by default).
      policy_vectors: the returned policy's vectors. ``"all"`` (default): every
        distinct vector the run built (:class:`VectorArchive`); its value function
        is uniformly improvable (``V <= H V`` at every belief), so the greedy policy
        earns at least the lower bound from ``b0`` and at least ``V(b)`` from every
        belief, on the belief set or off it. It holds several times the last
        sweep's vectors (RockSample_7_8), up to more than ten times as many
        (TagAvoid, Hallway). ``"final"``: the last sweep's set alone (smaller;
        its greedy policy can earn less than the bound off the belief set, as
        on RockSample_7_8).
      eps_random, p_upper: probabilities of a random action and of the upper bound's
        (the FIB's) greedy action during expansion (otherwise the lower
        bound's). ``p_upper=None`` (default): :func:`default_exploration`'s, 0.3
        where every state emits few observations (TagAvoid), 0.5 otherwise, at
        most ``1 - eps_random``. ``eps_random``'s default 0.05 was chosen by
        measurement on TagAvoid, Hallway, Hallway2 and RockSample_7_8
        (``benchmarks/offline.py``): more random actions delay TagAvoid's and
        Hallway's bounds and most of all RockSample_7_8's (Hallway2 alone
        gains a little from them), and with none RockSample_7_8's lower bound
        stalls below SARSOP's.
      root_children, corner_beliefs: beliefs in the set from the start, besides
        ``b0``: its children (every action, every observation) and the point
        mass of every live state (``None``: where they fill at most half of
        ``max_beliefs``); see :func:`initial_beliefs`. With them, and with
        ``b0`` and the wide beliefs backed up in every sweep, TagAvoid reaches
        SARSOP's bounds much sooner: its first expansions otherwise find few
        of the beliefs its early backups need.
      upper_bound: ``"sawtooth"`` (the FIB and a sawtooth bound that tightens
        as the solver runs), ``"fib"`` (the FIB with a lookahead at ``b0`` only)
        or ``"auto"`` (default: the sawtooth where beliefs are concentrated, a
        predicted support of at most ``S / 2``, or ``S <= 256``, and ``S <=``
        :data:`~pomdpjax.solvers.pbvi.bounds.MAX_SAWTOOTH_STATES`; TagAvoid's
        spread beliefs over 870 states keep the FIB: there a sawtooth round, whose
        ratios cost ``O(U S)`` per successor, outlasts a usual time limit, and
        so does one round over RockSample(11, 11)'s 247,809 states).
      upper_share: the largest share of the solving time (compilation
        excluded; counted from the end of the first sweep, and at least 2 s of
        solving from the start) spent on the
        sawtooth's rounds: its guided trajectories, upper backups along them,
        at the point masses and at ``b0``. Being a
        share of seconds, it makes the schedule depend on the clock: with the
        sawtooth on, two runs with the same seed can take different paths
        (on RockSample_7_8 the number of sweeps to the final bound varies by
        one between runs). A share counted in backups would be deterministic,
        but backups' costs differ too widely for a count to budget them (on
        Hallway it delays the 10 s bound several times over); with
        ``upper_bound="fib"`` the run depends on the seed alone.
      upper_trajectories: trajectories per expansion that follow HSVI's rule
        (upper-greedy action, observation drawn in proportion to its weighted
        gap) and along which the upper bound is backed up; the others stay as
        above.
      target_lower: stop as soon as the lower bound at ``b0`` reaches this value.
      optimize_programs: whether XLA optimises the run's programs (``True``,
        ``False``, or ``"auto"``: off where ``S A O <=``
        :data:`SMALL_MODEL_SIZE`, as on Tiger, whose backups cost microseconds
        while their optimisation is most of the time a cold run waits for).
        Off, JAX's ``jax_disable_most_optimizations`` is set for the run and
        restored after it (programs compiled in other threads meanwhile are
        built the same way); the results agree with optimised programs up to
        float rounding.
      tol: stop when ``upper - lower <= tol``, or when the belief set is full and a
        sweep improves the lower bound by less than ``tol * (1 - g)``.
      max_sweeps: cap on backups.
      backend: ``"xla"`` (the compiled kernels above), ``"numpy"`` (the same
        algorithm on the host in float64, nothing compiled:
        :mod:`pomdpjax.solvers.pbvi.host`), or ``"auto"`` (default): numpy for
        a model with ``S A O`` at most
        :data:`~pomdpjax.solvers.pbvi.host.AUTO_MAX_SIZE`, or at most
        :data:`~pomdpjax.solvers.pbvi.host.AUTO_MAX_SPARSE_SIZE` in the host
        path's sparse form (:mod:`pomdpjax.solvers.pbvi.hostmodel`), within
        :data:`~pomdpjax.solvers.pbvi.hostmodel.HOST_MAX_ELEMENTS`, whose
        XLA-only settings (``sparse_beliefs``, ``sparse_observations``,
        ``sparse_transitions``, ``optimize_programs``) are at their defaults,
        xla otherwise: on such models the compiler's wait is most of what a
        first solve costs, and NumPy reaches the same bounds sooner. With
        ``"numpy"``: a model too large or an XLA-only setting away from its
        default is a ``ValueError``; ``time_limit`` counts wall seconds
        (nothing compiles), ``upper_bound="auto"`` is the sawtooth (its rounds
        kept to ``upper_share``), and ``info["backend"]`` says which ran.

    Returns:
      :class:`OfflineResult` with the vectors of ``policy_vectors`` as the policy, ``lower``,
      ``upper`` (the smallest upper bound at ``b0`` found), ``history`` of
      ``(seconds, lower, upper)`` after every sweep and after every trajectory
      backup that raised the lower bound (a run with ``target_lower`` stops
      there when it meets the target), and ``info`` with ``beliefs``,
      ``vectors`` (the last set), ``policy_vectors``, ``time_to_target``,
      ``sweeps_per_expansion`` (the last used), ``trajectories`` (per
      expansion), ``depth``, ``p_upper``,
      ``support`` and ``obs_support`` (the static sizes of the last backups,
      ``None``: dense), ``upper_kind`` (``"sawtooth"`` or ``"fib+lookahead"``),
      ``upper_points`` and ``upper_s`` (the sawtooth's points and solving
      seconds), ``compile_s`` (seconds of the run spent compiling),
      ``optimized`` (whether XLA optimised the run's programs),
      ``programs`` (XLA programs the run built: compiled, or loaded from the
      persistent compilation cache; :class:`CompileCount`), ``programs_cached``
      (of those, the ones loaded), ``programs_by_function`` (``{jitted
      function: programs}``) and ``backend`` (``"xla"`` or ``"numpy"``; the
      numpy backend reports 0 programs and ``compile_s`` 0.0).
    """
    tl = check_settings(time_limit, num_trajectories, sweeps_per_expansion, batch, max_sweeps,
                        max_beliefs, upper_share, upper_trajectories, policy_vectors, upper_bound,
                        eps_random, p_upper)
    if backend not in ("auto", "xla", "numpy"):     # before any model conversion
        raise ValueError(f"backend must be 'auto', 'xla' or 'numpy', got {backend!r}")
    model = linear_model(model)
    if choose_backend(model, backend, sparse_beliefs=sparse_beliefs,
                      sparse_observations=sparse_observations,
                      sparse_transitions=sparse_transitions,
                      optimize_programs=optimize_programs) == "numpy":
        from pomdpjax.solvers.pbvi.host import pbvi_host

        return pbvi_host(model, tl, policy_vectors=policy_vectors, seed=seed,
                         max_beliefs=max_beliefs, num_trajectories=num_trajectories, depth=depth,
                         sweeps_per_expansion=sweeps_per_expansion, batch=batch,
                         trajectory_backups=trajectory_backups,
                         keep_all_vectors=keep_all_vectors, eps_random=eps_random,
                         p_upper=p_upper, root_children=root_children,
                         corner_beliefs=corner_beliefs, upper_bound=upper_bound,
                         upper_share=upper_share, upper_trajectories=upper_trajectories,
                         target_lower=target_lower, tol=tol, max_sweeps=max_sweeps,
                         verbose=verbose)
    optimized = optimize_programs_for(model, optimize_programs)
    with xla_optimizations(optimized), SolveClock() as clock, CompileCount() as programs:
        run = Run(model, tl, clock, seed=seed, max_beliefs=max_beliefs,
                  num_trajectories=num_trajectories, depth=depth,
                  sweeps_per_expansion=sweeps_per_expansion, batch=batch,
                  trajectory_backups=trajectory_backups, keep_all_vectors=keep_all_vectors,
                  sparse_beliefs=sparse_beliefs, sparse_observations=sparse_observations,
                  sparse_transitions=sparse_transitions, eps_random=eps_random, p_upper=p_upper,
                  root_children=root_children, corner_beliefs=corner_beliefs,
                  upper_bound=upper_bound, upper_share=upper_share,
                  upper_trajectories=upper_trajectories, target_lower=target_lower, tol=tol,
                  max_sweeps=max_sweeps, verbose=verbose)
        while not run.finished():
            run.begin_iteration()
            if run.expansion_due() and run.expand():   # target met, or out of time
                break
            if run.out_of_time():
                break
            run.sweep()
            if run.stalled():
                break
        res = run.result(policy_vectors)
    res.info.update(backend="xla", optimized=optimized, programs=programs.programs,
                    programs_cached=programs.cached,
                    programs_by_function=programs.by_function())
    return res


#: The settings only the XLA path takes, with their defaults.
XLA_ONLY = {"sparse_beliefs": True, "sparse_observations": True, "sparse_transitions": True,
            "optimize_programs": "auto"}


def choose_backend(model: Any, backend: str, **xla_settings: Any) -> str:
    """``"numpy"`` or ``"xla"``: the backend a :func:`pbvi` run with ``backend``
    takes on ``model`` (its linear-algebra interface), given its XLA-only
    settings ``xla_settings`` (the keys of :data:`XLA_ONLY`); see
    :func:`pbvi`'s ``backend`` for the rule. A ``ValueError`` names
    ``backend`` when it is misspelt, and the offending setting or the model
    when ``"numpy"`` cannot run."""
    from pomdpjax.solvers.pbvi.host import (AUTO_MAX_SIZE, AUTO_MAX_SPARSE_SIZE, host_fits,
                                            host_model, sparse_form)

    if backend not in ("auto", "xla", "numpy"):
        raise ValueError(f"backend must be 'auto', 'xla' or 'numpy', got {backend!r}")
    moved = [k for k, v in xla_settings.items() if v != XLA_ONLY[k]]
    if backend == "numpy":
        if moved:
            raise ValueError(f"backend='numpy' does not take {moved[0]} (an XLA-only setting); "
                             f"leave it at its default {XLA_ONLY[moved[0]]!r} or use "
                             f"backend='xla'")
        if not host_fits(model):
            host_model(model)          # raises the reason (sparse, or too large)
        return "numpy"
    if backend == "xla" or moved or not host_fits(model):
        return "xla"
    size = int(model.num_states) * int(model.num_actions) * int(model.num_obs)
    if size <= AUTO_MAX_SIZE or (size <= AUTO_MAX_SPARSE_SIZE and sparse_form(model)):
        return "numpy"
    return "xla"


#: ``optimize_programs="auto"`` leaves XLA's optimisations off for models of
#: at most this many ``S A O`` (states x actions x observations).
SMALL_MODEL_SIZE = 1024


def optimize_programs_for(model: Any, setting: bool | str) -> bool:
    """Whether a run with ``optimize_programs=setting`` on ``model`` has XLA
    optimise its programs (``"auto"``: unless ``S A O <=``
    :data:`SMALL_MODEL_SIZE`; a model without those sizes: optimised)."""
    if isinstance(setting, bool):
        return setting
    if setting != "auto":
        raise ValueError(f"optimize_programs must be True, False or 'auto', got {setting!r}")
    try:
        size = int(model.num_states) * int(model.num_actions) * int(model.num_obs)
    except (AttributeError, TypeError, ValueError):
        return True
    return size > SMALL_MODEL_SIZE


@contextmanager
def xla_optimizations(on: bool) -> Iterator[None]:
    """Within the block, JAX compiles with XLA's optimisations as ``on`` says
    where it would otherwise optimise (``jax_disable_most_optimizations`` set,
    then restored; a process that has them off keeps them off)."""
    before = bool(jax.config.read("jax_disable_most_optimizations"))
    if on or before:
        yield
        return
    jax.config.update("jax_disable_most_optimizations", True)
    try:
        yield
    finally:
        jax.config.update("jax_disable_most_optimizations", before)


def check_settings(time_limit: Any, num_trajectories: Any, sweeps_per_expansion: Any, batch: Any,
                   max_sweeps: Any, max_beliefs: Any, upper_share: float, upper_trajectories: Any,
                   policy_vectors: str, upper_bound: str, eps_random: float,
                   p_upper: float | None) -> float:
    """The time limit in seconds, once :func:`pbvi`'s settings are checked (a
    ``ValueError`` naming the first bad one otherwise)."""
    tl = check_time_limit(time_limit, "time_limit")
    if tl is None:
        raise ValueError("time_limit must be a positive number of seconds, got None")
    if isinstance(sweeps_per_expansion, str) and sweeps_per_expansion != "auto":
        raise ValueError(f"sweeps_per_expansion must be a positive integer, 'auto' or None, "
                         f"got {sweeps_per_expansion!r}")
    for name, v in (("num_trajectories", 1 if num_trajectories is None else num_trajectories),
                    ("sweeps_per_expansion", 1 if sweeps_per_expansion in (None, "auto")
                     else sweeps_per_expansion),
                    ("batch", batch),
                    ("max_sweeps", max_sweeps)):
        if int(v) <= 0:
            raise ValueError(f"{name} must be a positive integer, got {v}")
    if max_beliefs is not None and int(max_beliefs) <= 0:
        raise ValueError(f"max_beliefs must be a positive integer, got {max_beliefs}")
    if not 0.0 <= upper_share <= 1.0:
        raise ValueError(f"upper_share must be in [0, 1], got {upper_share}")
    if int(upper_trajectories) <= 0:
        raise ValueError(f"upper_trajectories must be a positive integer, got {upper_trajectories}")
    if policy_vectors not in ("all", "final"):
        raise ValueError(f"policy_vectors must be 'all' or 'final', got {policy_vectors!r}")
    if upper_bound not in ("auto", "sawtooth", "fib"):
        raise ValueError(f"upper_bound must be 'auto', 'sawtooth' or 'fib', got {upper_bound!r}")
    if not 0.0 <= eps_random <= 1.0:
        raise ValueError(f"eps_random must be a probability, got {eps_random}")
    if p_upper is not None and not (0.0 <= p_upper <= 1.0 and eps_random + p_upper <= 1.0):
        raise ValueError(f"eps_random={eps_random} and p_upper={p_upper} must be probabilities "
                         f"with sum at most 1")
    return tl


class Run:
    """One PBVI run's state (host side) and its steps: the set-up
    (:meth:`__init__`), then iterations of :meth:`expand` (forward simulation,
    the trajectory backup, the sawtooth round, new beliefs) and :meth:`sweep`
    (one Perseus sweep over the belief set), until :meth:`finished` or
    :meth:`stalled`; :meth:`result` packs the outcome. :func:`pbvi` is the
    loop; the settings are its arguments (checked by :func:`check_settings`)."""

    def __init__(self, model: Any, time_limit: float, clock: SolveClock, *, seed: int,
                 max_beliefs: int | None,
                 num_trajectories: int | None, depth: int | None,
                 sweeps_per_expansion: int | str | None, batch: int, trajectory_backups: bool,
                 keep_all_vectors: bool, sparse_beliefs: bool, sparse_observations: bool,
                 sparse_transitions: bool, eps_random: float, p_upper: float | None,
                 root_children: bool, corner_beliefs: bool | None, upper_bound: str,
                 upper_share: float, upper_trajectories: int, target_lower: float | None,
                 tol: float, max_sweeps: int, verbose: bool) -> None:
        self.clock = clock         # the time limit counts its ``elapsed`` (no compilation)
        self.tl = time_limit
        model = linear_model(model)
        if sparse_transitions:
            model = with_predecessor_lists(with_successor_lists(model))
        self.model = model
        self.gamma = check_discount(model, "pbvi")
        self.S = model.num_states
        self.groups = transition_groups(model)
        self.obs_k = observations_per_state(model) if sparse_observations else None
        self.depth, self.num_trajectories, self.p_upper, spe_default = exploration_settings(
            self.obs_k, self.gamma, depth, num_trajectories, p_upper, eps_random)
        self.eps_random = eps_random
        self.user_max_beliefs = max_beliefs
        self.max_b = int(max_beliefs) if max_beliefs is not None else default_max_beliefs(model)
        self.batch = batch
        self.trajectory_backups = trajectory_backups
        self.keep_all_vectors = keep_all_vectors
        self.sparse_beliefs = sparse_beliefs
        self.upper_share = upper_share
        self.upper_trajectories = int(upper_trajectories)
        self.target_lower = target_lower
        self.tol = tol
        self.max_sweeps = max_sweeps
        self.verbose = verbose
        self.b0 = np.asarray(model.b0, np.float32)
        # host arrays go to the device with ``device_array``: ``jnp.asarray`` and eager
        # operations would each compile a small program (cold runs)
        self.b0_j = device_array(self.b0, np.float32)
        k0 = self.init_upper(upper_bound)
        self.init_lower(k0, seed, root_children, corner_beliefs)
        if sweeps_per_expansion is None:
            sweeps_per_expansion = spe_default
        self.spe_auto = sweeps_per_expansion == "auto"
        self.spe = 2 if self.spe_auto else int(sweeps_per_expansion)
        self.since_expansion = self.spe          # sweeps since the last expansion
        self.obs_support = None    # set from the first expansion's observation counts
        self.obs_dense = not sparse_observations
        self.sweeps = 0
        self.full = False
        self.stalls = 0
        self.upper_stalls = 0
        self.saturated = False

    def init_upper(self, upper_bound: str) -> jax.Array:
        """The upper bound at ``b0`` (the FIB, with a one-step lookahead at
        ``b0``), ``b0``'s width and the supports it sizes, and the sawtooth's
        points where it is on. Returns ``b0``'s key (:func:`belief_keys`)."""
        model, S, b0 = self.model, self.S, self.b0
        fib = fast_informed_bound(model)
        self.q_up = fib.policy.alphas
        self.upper = min(float(fib.upper), float(lookahead_upper(model, self.b0_j, self.q_up)))
        # each belief's width (:func:`widths_of`): it sizes the supports
        w0, k0 = self.host_widths_and_keys(b0[None])[:2]
        self.widths = [int(w0[0])]   # one per belief
        self.max_support = self.widths[0]
        self.support = support_bucket(self.max_support, S) if self.sparse_beliefs else None
        if upper_bound == "auto":
            upper_bound = auto_upper_bound(self.support, S)
        self.saw = UpperPoints(self.q_up) if upper_bound == "sawtooth" else None
        self.upper_s = 0.0         # seconds spent on sawtooth backups
        self.upper_from = None     # they are budgeted from the first sweep's end (>= 2 s)
        self.sim_bound = None      # the bound the expansion's last simulation took
        self.ahead: Any = None     # the sweep's program compiling ahead (a thread)
        # the upper backups' last rows: b0, then every point mass up to MAX_CORNER_STATES
        self.corner_support = None
        self.upper_tail = device_array(b0[None], np.float32)
        if self.saw is not None and S <= MAX_CORNER_STATES:
            eye = np.eye(S, dtype=np.float32)
            self.upper_tail = device_array(np.concatenate([b0[None], eye]), np.float32)
            self.corner_support = support_bucket(
                int(max_pred_support(model, device_array(eye, np.float32))), S)
        return k0

    def host_widths_and_keys(self, rows: np.ndarray) -> tuple:
        """:func:`widths_and_keys` of host beliefs ``rows`` float32[n, S], in
        blocks of the expansion's shape ``[depth, num_trajectories, S]`` (the
        last padded with copies of ``b0``), so that ``b0``, the initial beliefs
        and every expansion share one program (and the belief buffer's update,
        :func:`put_beliefs`, one source shape). Where a block would exceed
        2^24 entries (the largest models) the rows go as one array instead.
        Returns ``(widths int[n], keys uint32[n, 2], [(block on device, rows
        used)])``."""
        S, n = self.S, rows.shape[0]
        H, K = self.depth, self.num_trajectories
        if H * K * S > 1 << 24:
            src = device_array(rows, np.float32)
            w, k = widths_and_keys(self.model, src)
            return np.asarray(w), np.asarray(k), [(src, n)]
        ws, ks, blocks = [], [], []
        for lo in range(0, n, H * K):
            part = rows[lo:lo + H * K]
            block = np.broadcast_to(self.b0, (H * K, S)).copy()
            block[:part.shape[0]] = part
            src = device_array(block.reshape(H, K, S), np.float32)
            w, k = widths_and_keys(self.model, src)
            ws.append(np.asarray(w)[:part.shape[0]])
            ks.append(np.asarray(k)[:part.shape[0]])
            blocks.append((src, part.shape[0]))
        return np.concatenate(ws), np.concatenate(ks), blocks

    def min_capacity(self, num_obs: int) -> int:
        """The smallest vector capacity: as large as keeps one batch's backup near
        3e8 flops (fewer capacities, fewer compilations)."""
        per_vec = int(self.batch) * num_obs * self.S * self.model.num_actions
        return int(min(512, max(64, 1 << int(math.log2(max(1.0, 3e8 / per_vec))))))

    def init_lower(self, k0: jax.Array, seed: int, root_children: bool,
                   corner_beliefs: bool | None) -> None:
        """The vector set (the blind-policy vectors) and its archive, the belief
        set (``b0``, its children and the corners) and the lower bound at ``b0``."""
        model = self.model
        self.min_cap = self.min_capacity(model.num_obs)
        # the lower backups' support (:func:`lower_support`), set at the first
        # expansion; beliefs wider than it (``b0`` on TagAvoid) are scored densely
        self.lsup: int | None | str = "unset" if self.sparse_beliefs else None
        blind = blind_lower_bound(model)
        self.alphas = np.asarray(blind.alphas)
        self.actions = np.asarray(blind.actions)
        self.archive = VectorArchive()
        self.archive.add(self.alphas, self.actions)
        # the beliefs live in the sweep's device buffer (:func:`belief_buffer`): row 0
        # is b0, and ``pending`` holds those queued since the last sweep
        self.n_beliefs = 1
        self.pending: list = []
        self.B_dev, self.n_dev = None, 0  # the sweep's belief buffer (its first n_dev rows)
        self.sweep_out = None      # the sweep's output buffers (donated from sweep to sweep)
        self.traj_out = None       # the trajectory backup's (donated from call to call)
        self.sup_buf = None        # its rows' top_k (:func:`support_buffer`)
        self.seen = set(keys_to_int(k0))   # the beliefs' keys (:func:`belief_keys`)
        self.key = jax.random.key(seed)
        init = initial_beliefs(model, self.b0_j, self.max_b, root_children, corner_beliefs)
        if init.shape[0]:
            iw, ik, blocks = self.host_widths_and_keys(init)
            at = 0
            for block, n in blocks:
                self.add_beliefs(ik[at:at + n], block, np.arange(n), iw[at:at + n])
                at += n
        # b0's support only (RockSample_7_8: 256 of 12,800 states), in float64
        self.b0_nz = np.flatnonzero(self.b0)
        self.b0_p = self.b0[self.b0_nz].astype(np.float64)
        self.lower = self.lower_at_b0(self.alphas)
        self.hist = [(self.clock.wall(), self.lower, self.upper)]
        self.time_to_target = (0.0 if (self.target_lower is not None
                                       and self.lower >= self.target_lower) else None)

    def add_beliefs(self, keys: Any, src: jax.Array, rows: Any,
                    row_widths: Any) -> tuple[int, bool]:
        """Queues the rows ``rows`` of ``src`` (float32[..., S] on device) whose
        keys are new, for the belief buffer (normalised there), until the set
        holds ``max_b``: ``(rows added, whether the set is full)``."""
        take = []
        full = False
        for h, r, wd in zip(keys_to_int(keys), rows, row_widths):
            if self.n_beliefs >= self.max_b:
                full = True
                break
            if h not in self.seen:
                self.seen.add(h)
                take.append(int(r))
                self.widths.append(int(wd))
                self.n_beliefs += 1
        self.pending.append((src, np.asarray(take, np.int64)))
        return len(take), full

    def lower_at_b0(self, al: np.ndarray) -> float:
        """``max_i al[i] . b0`` in float64, on ``b0``'s support."""
        return float(np.max(al[:, self.b0_nz].astype(np.float64) @ self.b0_p))

    def record(self, what: str) -> bool:
        """Append ``(seconds, lower, upper)`` to the history; True when the lower
        bound meets ``target_lower`` for the first time."""
        now = self.clock.wall()
        self.hist.append((now, self.lower, self.upper))
        if self.verbose:
            print(f"[pbvi] t={now:.2f}s {what} lower={self.lower:.4f} upper={self.upper:.4f}")
        if (self.target_lower is not None and self.lower >= self.target_lower
                and self.time_to_target is None):
            self.time_to_target = now
            return True
        return False

    def out_of_time(self) -> bool:
        """Whether the time limit is spent (solving time, compilation excluded:
        :meth:`SolveClock.elapsed`); never before the first sweep, so a result
        always has one."""
        return self.sweeps > 0 and self.clock.elapsed() >= self.tl

    def finished(self) -> bool:
        """Whether the run stops before another iteration: the time limit, the
        sweep cap, the target met, or the bounds within ``tol``."""
        if self.out_of_time() or self.sweeps >= self.max_sweeps:
            return True
        if self.time_to_target is not None and self.target_lower is not None:
            return True
        return self.upper - self.lower <= self.tol

    def begin_iteration(self) -> None:
        """The bounds at the iteration's start (:meth:`stalled` compares with them)."""
        self.upper_before = self.upper
        self.lower_start = self.lower
        self.tighten = False

    def expansion_due(self) -> bool:
        """Whether this iteration expands the belief set (``spe`` sweeps since the
        last expansion, and the set not full)."""
        self.expand_now = not self.full and self.since_expansion >= self.spe
        return self.expand_now

    def expand(self) -> bool:
        """One expansion: trajectories simulated forward from ``b0``
        (:meth:`simulate`), the static sizes they call for (:meth:`resize`),
        their backup last step first (:meth:`backup_trajectories`), the sawtooth
        round along the guided ones, and their new beliefs queued for the set.
        True when the run stops here: the trajectory backup met
        ``target_lower``, or the time limit is spent (checked after each
        phase)."""
        self.since_expansion = 0
        new_b, ok, n_obs, new_sup = self.simulate()
        tw, tkeys = widths_and_keys(self.model, new_b)
        tw = np.asarray(tw).reshape(ok.shape)
        traj_wide = self.resize(tw, ok, n_obs)
        cap_a = capacity(self.alphas.shape[0], self.min_cap)
        most = self.alphas.shape[0] + (self.depth + 1) * self.num_trajectories
        if self.sweeps == 0 and self.ahead is None and capacity(most, self.min_cap) == cap_a:
            # the first sweep's program compiles in the background while the
            # trajectory backup compiles and runs, where the sweep's vector
            # capacity is sure (the backup's new vectors cannot raise it:
            # Tiger, Hallway), so the guess is not wasted work
            self.compile_sweep_ahead(cap_a)
        if self.out_of_time():
            return True
        if self.trajectory_backups and self.backup_trajectories(new_b, ok, new_sup, traj_wide):
            return True
        if self.tighten:
            if self.out_of_time():
                return True
            tu = self.clock.elapsed()
            self.upper = min(self.upper, tighten_upper(
                self.model, self.saw, self.bound, new_b, ok, self.n_up, self.upper_tail,
                self.b0, self.support, self.corner_support))
            self.upper_s += self.clock.elapsed() - tu
        # trajectory by trajectory (host-side transposes: no compilation)
        ok_t = np.asarray(ok).swapaxes(0, 1).reshape(-1)
        rows_t = np.arange(ok.size).reshape(ok.shape).swapaxes(0, 1).reshape(-1)[ok_t]
        new_w = tw.swapaxes(0, 1).reshape(-1)[ok_t]
        new_k = np.asarray(tkeys).reshape(ok.shape + (2,)).swapaxes(0, 1).reshape(-1, 2)[ok_t]
        added, self.full = self.add_beliefs(new_k, new_b, rows_t, new_w)
        self.saturated = added == 0
        return False

    def simulate(self) -> tuple:
        """The expansion's trajectories (:func:`simulate_beliefs`), the first
        ``upper_trajectories`` guided by the sawtooth where its round is due
        (``self.tighten``): ``(beliefs [H, K, S], live [H, K], observation
        counts [H, K], tracked supports or None)``."""
        self.key, k = split_key(self.key)
        self.n_al = self.alphas.shape[0]
        self.cap_a = capacity(self.n_al, self.min_cap)
        self.al_pad, self.ac_pad = pad_set(self.alphas, self.actions, self.cap_a)
        # upper backups (and the trajectories that guide them) take at most
        # ``upper_share`` of the solving time so far (compilation excluded),
        # unless the lower bound has stalled (then the time would go to sweeps
        # that change nothing)
        self.tighten = (self.saw is not None and self.upper_from is not None
                        and (self.stalls > 0 or self.upper_s <= self.upper_share
                             * (self.clock.elapsed() - self.upper_from)))
        self.n_up = min(self.upper_trajectories, self.num_trajectories)
        tu = self.clock.elapsed()
        self.bound = bound = self.saw.bound() if self.tighten else None
        if self.saw is not None:
            # the last packed bound when the round is not due: the simulation
            # then skips its guided branch (``guided`` False) in the same
            # program as a guided call (one program, not two)
            if bound is not None or self.sim_bound is None:
                self.sim_bound = bound if bound is not None else self.saw.bound()
            bound = self.sim_bound
        kk = upper_k(self.support, self.S)
        # the set transposed once, for the simulation's and the trajectory
        # backup's row gathers (rather than by each: a transpose of
        # RockSample_7_8's 256-512 x 12,800 sets is not negligible)
        self.al_pad_t = transpose(self.al_pad) if self.support is not None else None
        out = simulate_beliefs(
            self.model, k, (self.al_pad, self.ac_pad), self.q_up, self.b0_j,
            np.float32(self.eps_random), np.float32(self.p_upper),
            num_traj=self.num_trajectories, depth=self.depth, bound=bound,
            num_guided=self.n_up if bound is not None else 0, support=self.support, k=kk,
            sequential=bound is not None and sequential_upper(self.model, self.n_up,
                                                              bound.num_points,
                                                              self.support or kk),
            lower_set_t=self.al_pad_t,
            guided=None if bound is None else device_array(self.tighten, bool))
        if self.tighten:
            jax.block_until_ready(out[0])
            self.upper_s += self.clock.elapsed() - tu
        return out

    def resize(self, tw: np.ndarray, ok: jax.Array, n_obs: jax.Array) -> jax.Array | None:
        """The static sizes after an expansion whose beliefs have widths ``tw``
        int[H, K] (live where ``ok``) and observation counts ``n_obs``: the
        supports, ``obs_support`` (only grows), and with the first of it the
        belief cap and the smallest vector capacity; the padded set follows a
        capacity raised. Returns which trajectory beliefs are wider than the
        lower backups' support (bool[H, K] on device, or None)."""
        model, S = self.model, self.S
        self.max_support = max(self.max_support, int(tw.max()))
        self.support = support_bucket(self.max_support, S) if self.sparse_beliefs else None
        if self.sparse_beliefs:
            self.lsup = lower_support(np.concatenate([np.asarray(self.widths),
                                                      tw[np.asarray(ok)]]), S, self.lsup)
        traj_wide = None if self.lsup is None else device_array(tw > self.lsup, bool)
        if not self.obs_dense:
            kb = obs_bucket(np.asarray(n_obs)[np.asarray(ok)], model.num_obs)
            if kb is None:
                self.obs_dense, self.obs_support = True, None
            else:        # only grows: each new size is a new compilation
                first = self.obs_support is None
                self.obs_support = max(self.obs_support or 0, kb)
                if first:
                    # cheaper backups afford a larger belief set (sized once,
                    # so the belief buffer keeps one shape) and a larger
                    # smallest vector capacity (TagAvoid 64 -> 512: three
                    # compilations of each kernel fewer)
                    self.min_cap = self.min_capacity(self.obs_support)
                    if self.user_max_beliefs is None:
                        self.max_b = default_max_beliefs(model, num_obs=self.obs_support)
        if capacity(self.n_al, self.min_cap) != self.cap_a:
            # a capacity raised by the observation count above: the trajectory
            # backup takes it already (TagAvoid: one compilation fewer)
            self.cap_a = capacity(self.n_al, self.min_cap)
            self.al_pad, self.ac_pad = pad_set(self.alphas, self.actions, self.cap_a)
            self.al_pad_t = None
        return traj_wide

    def backup_trajectories(self, new_b: jax.Array, ok: jax.Array, new_sup: jax.Array | None,
                            traj_wide: jax.Array | None) -> bool:
        """The trajectory backup (:func:`trajectory_backup`) of the expansion's
        beliefs, then ``b0`` where it is within the support; its vectors join
        the set and the archive. True when the lower bound it raised meets
        ``target_lower``."""
        lsup = self.lsup
        with_root = lsup is None or self.widths[0] <= lsup
        rows_tb = (ok.shape[0] + with_root) * ok.shape[1]
        if self.traj_out is None or self.traj_out[0].shape[0] != rows_tb:
            # fresh buffers uploaded, not made on device: the backup then has
            # one signature (``out`` given) from its first call, one program
            self.traj_out = (device_array(np.zeros((rows_tb, self.S), np.float32), np.float32),
                             device_array(np.zeros(rows_tb, np.int32), np.int32))
        buf_a, buf_u = trajectory_backup(self.model, new_b, ok, self.al_pad, self.ac_pad,
                                         support=lsup, obs_support=self.obs_support,
                                         groups=self.groups, obs_per_state=self.obs_k,
                                         wide=traj_wide,
                                         traj_support=new_sup if lsup == self.support else None,
                                         root=self.b0_j if with_root else None,
                                         out=self.traj_out, alphas_t=self.al_pad_t)
        # the set and its new vectors, joined on the host (the set is here);
        # the rows are copied off the buffers, which the next call reuses
        new_a, new_u = host_rows(buf_a, rows_tb), host_rows(buf_u, rows_tb)
        self.traj_out = (buf_a, buf_u)
        self.alphas, self.actions = dedupe(np.concatenate([self.alphas, new_a]),
                                           np.concatenate([self.actions, new_u]))
        self.archive.add(self.alphas, self.actions, distinct=True)
        # the set with its new vectors is a valid lower bound already:
        # where they raise b0's value, it is recorded (and a target met)
        # now, not after the sweep (on RockSample_7_8 about half the runs meet
        # SARSOP's 1 s bound here, a sweep earlier)
        traj_lower = self.lower_at_b0(new_a)
        if traj_lower > self.lower:
            self.lower = traj_lower
            if self.record(f"trajectory backup |Gamma|={self.alphas.shape[0]}"):
                return True
        return False

    def compile_sweep_ahead(self, cap_a: int) -> None:
        """Compiles, in a background thread, the sweep's program for a vector
        capacity ``cap_a`` with the sizes known now (:func:`perseus_sweep`'s
        call in :meth:`sweep`, its arrays as shapes): the sweep then finds it
        built (:meth:`await_ahead`) instead of compiling it. A guess that turns
        out wrong (the sizes changed meanwhile) costs only the background
        work; an error there is dropped (the sweep compiles as usual)."""
        import threading

        S = self.S
        cap_m = -(-self.max_b // 64) * 64
        sup = None if self.lsup == "unset" else self.lsup
        wide, wide_idx, wide_batch, _ = self.wide_rows(sup, cap_m)
        sweep_b = int(min(self.batch, cap_m))
        n_out = sweep_rows(cap_m, cap_a, sweep_b, sup is not None and wide is not None)

        def shape(*sh: int, dtype: Any = np.float32) -> jax.ShapeDtypeStruct:
            return jax.ShapeDtypeStruct(sh, dtype)
        args = (self.model, self.key, shape(cap_m, S), shape(cap_m, dtype=bool),
                shape(cap_a, S), shape(cap_a, dtype=np.int32))
        kwargs = dict(batch=sweep_b, support=sup, obs_support=self.obs_support,
                      groups=self.groups, obs_per_state=self.obs_k, wide=wide,
                      wide_idx=wide_idx, wide_batch=wide_batch,
                      belief_support=None if sup is None else (
                          shape(cap_m, sup), shape(cap_m, sup, dtype=np.int32)),
                      always=shape(cap_m, dtype=bool),
                      out=(shape(n_out, S), shape(n_out, dtype=np.int32)))

        def build() -> None:
            try:
                perseus_sweep.lower(*args, **kwargs).compile()
            except Exception:      # noqa: BLE001 - a guess; the sweep compiles itself
                pass
        self.ahead = threading.Thread(target=build, name="pbvi-compile-ahead", daemon=True)
        self.ahead.start()

    def await_ahead(self) -> None:
        """Waits for :meth:`compile_sweep_ahead`'s program (if one is being built)."""
        if self.ahead is not None and self.ahead is not False:
            self.ahead.join()
            self.ahead = False       # done: no more ahead-of-time builds this run

    def sweep(self) -> None:
        """One Perseus sweep (:func:`perseus_sweep`) over the belief set against
        the set padded to its capacity, ``b0`` and the wide beliefs backed up
        whatever covers them; the new set replaces the old (the old joins it
        when the sweep stopped with beliefs pending or ``keep_all_vectors``)."""
        model, S = self.model, self.S
        M = self.n_beliefs
        n_al = self.alphas.shape[0]
        # The belief buffer has its final size from the start and the vector buffer
        # doubles from min_cap: a handful of compilations per run (compilation, not
        # arithmetic, dominates small problems on a CPU).
        # a multiple of 64 rows: XLA:CPU runs the sweep several times slower on a
        # buffer of an odd row count such as RockSample_7_8's cap of 1,550
        cap_m = -(-self.max_b // 64) * 64
        cap_a = capacity(n_al, self.min_cap)
        n_before = self.n_dev   # a rebuilt buffer has a new size: its top_k is redone whole
        self.B_dev, self.n_dev = belief_buffer(self.B_dev, self.n_dev, self.pending, self.b0,
                                               cap_m)
        al_pad, ac_pad = pad_set(self.alphas, self.actions, cap_a)
        valid = np.arange(cap_m) < M
        self.key, k = split_key(self.key)
        sup = None if self.lsup == "unset" else self.lsup
        self.sup_buf = support_buffer(self.sup_buf, self.B_dev, n_before, self.n_dev, sup,
                                      copies_after=True)
        wide, wide_idx, wide_batch, always = self.wide_rows(sup, cap_m)
        sweep_b = int(min(self.batch, cap_m))
        n_out = sweep_rows(cap_m, cap_a, sweep_b, sup is not None and wide is not None)
        if self.sweep_out is None or self.sweep_out[0].shape[0] != n_out:
            self.sweep_out = zero_rows(n_out, S)
        self.await_ahead()
        buf_a, buf_u, count, complete = perseus_sweep(
            model, k, self.B_dev, device_array(valid, bool), al_pad, ac_pad, batch=sweep_b,
            support=sup, obs_support=self.obs_support, groups=self.groups,
            obs_per_state=self.obs_k, wide=wide, wide_idx=wide_idx, wide_batch=wide_batch,
            belief_support=None if self.sup_buf is None else self.sup_buf[:2],
            always=device_array(always, bool), out=self.sweep_out)
        # ``keep_all_vectors`` keeps the old set as an incomplete sweep does
        new_a, new_u = sweep_set(buf_a, buf_u, count, bool(complete) and not self.keep_all_vectors,
                                 self.alphas, self.actions)
        self.sweep_out = (buf_a, buf_u)     # the next sweep writes into them
        self.alphas, self.actions = dedupe(new_a, new_u)
        self.archive.add(self.alphas, self.actions, distinct=True)
        if not np.all(np.isfinite(self.alphas)):
            raise FloatingPointError("pbvi produced non-finite alpha vectors (check the model)")
        self.sweeps += 1
        if self.upper_from is None:
            self.upper_from = max(self.clock.elapsed(), UPPER_START_S)
        new_lower = self.lower_at_b0(self.alphas)
        self.improved = new_lower - self.lower_start
        self.lower = new_lower
        self.record(f"sweep={self.sweeps} |B|={M} |Gamma|={self.alphas.shape[0]}")
        self.since_expansion += 1

    def wide_rows(self, sup: int | None, cap_m: int) -> tuple:
        """The sweep's wide beliefs (wider than the support ``sup``): ``(wide
        bool[cap_m], wide_idx int32[W], wide_batch, always bool[cap_m])`` (the
        first three None when there are none), ``always`` flagging ``b0`` and
        them (backed up in every sweep)."""
        wide, wide_idx, wide_batch = None, None, None
        rows = (np.flatnonzero(np.asarray(self.widths) > sup) if sup is not None
                else np.zeros(0, np.int64))
        if rows.size:
            # without wide beliefs (RockSample_7_8) the sweep has no dense
            # branch and compiles faster, a gain at each of its few compilations a run
            wide = np.zeros(cap_m, bool)
            wide[rows] = True
            wide_idx = np.zeros(capacity(max(1, rows.size), 16), np.int32)
            wide_idx[:rows.size] = rows
            wide, wide_idx = device_array(wide, bool), device_array(wide_idx, np.int32)
            # the wide beliefs' own batches: a power of two, at least 8 (TagAvoid has
            # 2 to 4 wide beliefs: sized to their count, the sweep would recompile
            # as the count changes, seconds each time, while a dense backup of 8
            # rows costs milliseconds)
            wide_batch = capacity(max(1, rows.size), 8)
        always = np.zeros(cap_m, bool)
        always[0] = True
        always[rows] = True
        return wide, wide_idx, wide_batch, always

    def stalled(self) -> bool:
        """After a sweep: whether the run has stalled (the set full or adding
        nothing new and the lower bound not moving for three sweeps; with the
        sawtooth, its last two rounds not moving the upper bound either); also
        drops ``"auto"`` sweeps per expansion to 1 after a sweep alone that left
        the lower bound unchanged."""
        thr = self.tol * (1.0 - self.gamma)
        if self.spe_auto and not self.expand_now and self.improved < thr:
            self.spe = 1           # a sweep alone did not move the bound at b0
        self.stalls = (self.stalls + 1 if ((self.full or self.saturated) and self.improved < thr)
                       else 0)
        if self.tighten:
            self.upper_stalls = self.upper_stalls + 1 if self.upper_before - self.upper < thr else 0
        return self.stalls >= 3 and (self.saw is None or self.full or self.upper_stalls >= 2)

    def result(self, policy_vectors: str) -> OfflineResult:
        """The run's :class:`OfflineResult` (see :func:`pbvi`)."""
        saw = self.saw
        pol_a, pol_u = (self.archive.arrays() if policy_vectors == "all"
                        else (self.alphas, self.actions))
        policy = AlphaVectorPolicy(device_array(pol_a, np.float32), device_array(pol_u, np.int32))
        value = float(np.max(np.asarray(pol_a, np.float32) @ self.b0))      # as policy.value(b0)
        return OfflineResult(
            policy=policy, lower=self.lower, upper=self.upper, value=value,
            wall_s=self.clock.wall(), iterations=self.sweeps,
            history=tuple(self.hist),
            info={"solver": "pbvi", "beliefs": self.n_beliefs,
                  "vectors": int(self.alphas.shape[0]),
                  "policy_vectors": int(pol_a.shape[0]),
                  "time_to_target": self.time_to_target,
                  "sweeps_per_expansion": self.spe, "trajectories": self.num_trajectories,
                  "depth": self.depth, "p_upper": float(self.p_upper),
                  "support": None if self.lsup == "unset" else self.lsup,
                  "obs_support": self.obs_support,
                  "upper_points": 0 if saw is None else len(saw),
                  "upper_s": self.upper_s, "compile_s": self.clock.compile_s(),
                  "upper_kind": "fib+lookahead" if saw is None else "sawtooth"})


#: The time limit of ``eval --solver pbvi`` and ``solve --solver pbvi`` (seconds).
DEFAULT_TIME_LIMIT = 10.0
