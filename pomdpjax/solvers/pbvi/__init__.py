"""Point-based value iteration (PBVI / Perseus-style backups) with bounds.

The solver keeps a set ``B`` of reachable beliefs (``float32[M, S]``) and a set of
alpha vectors ``Gamma`` (``float32[N, S]``), and alternates

1. **backups**, vectorised over the whole belief set under one ``jit``: for every
   belief ``b`` and action ``a``, the predicted belief ``p = predict(b, a)``, the
   unnormalised successors ``p * O[a, :, o]`` for every observation, the vector of
   ``Gamma`` that is best at each, and the backed-up vector::

       alpha_{a,b} = R(a) + g expect_next(sum_o O[a, :, o] * alpha_{i*(b,a,o)}, a)

   Every action is scored at ``b`` without building its vector
   (``b . alpha_{a,b} = b . R(a) + g sum_o max_i p_o . alpha_i``), and only the best
   action's vector is formed; actions with the same transition rows share their
   prediction (:func:`transition_groups`). The best action's vector is kept for
   ``b`` when it improves on ``b``'s current
   value, otherwise ``b``'s current best vector is kept (the Perseus rule), so the
   value at every belief of ``B``, ``b0`` included, never decreases. ``Gamma``
   becomes the distinct winners. Cost per sweep: ``O(A * M * N * O * K)`` flops,
   ``K`` the largest support of a predicted belief (``S`` when beliefs are
   spread), plus ``A * M`` calls of ``predict`` (one per group) and ``M`` of
   ``expect_next``.
2. **belief expansion** by forward simulation: a batch of trajectories from ``b0``
   (one ``lax.scan``, all trajectories at once), each step choosing the lower
   bound's greedy action, the upper bound's greedy action or a random one, and an
   observation drawn from ``P(o | b, a)``; new distinct beliefs join ``B``, and the
   trajectories are backed up from their last step to their first
   (:func:`trajectory_backup`).

Where beliefs are concentrated (a support of at most ``S / 2`` states), vectors
are scored on the supports only, through the transposed set ``float32[S, N]``:
the kernels gather its rows, which XLA:CPU does several times faster than
gathering columns of ``float32[N, S]`` (on RockSample_7_8, whose beliefs hold few
states, it decides a backup's cost). The support is sized for nearly every
belief, not the widest: the few wider ones are scored densely
(:func:`lower_support`). Sized for the widest, every backup on TagAvoid would be
dense: there only ``b0``, uniform over 870 states, and a few beliefs in a
thousand exceed 28 states.

Bounds at ``b0``:

- **lower**: ``max_{alpha in Gamma} alpha . b0``. ``Gamma`` starts from the
  blind-policy vectors ("always do ``a``", iterated up from the constant
  ``min(R) / (1 - g)``, so each is the value of a real policy or below it) and every
  backed-up vector is the value of a conditional plan over vectors already in the
  set, so every vector is a lower bound on ``V*`` and so is their maximum.
- **upper**: the fast informed bound at ``b0`` (:mod:`pomdpjax.solvers.qmdp`),
  tightened by a one-step lookahead at ``b0``
  (``max_a R(b0,a) + g sum_o P(o|b0,a) FIB(b0^{a,o})``, never looser than FIB itself
  because the FIB is a fixed point of a relaxation of the Bellman operator), and
  where affordable by a sawtooth bound (:mod:`pomdpjax.solvers.sawtooth`) whose
  points are made by upper backups along a few HSVI-guided trajectories per
  expansion (upper-greedy action, observation drawn by weighted gap), at the
  point masses and at ``b0``; these rounds get at most ``upper_share`` of the
  time, after the first two seconds.

Two more exact reductions pay on models with many observations and sparse
transitions, such as TagAvoid (870 states, 30 observations): a backup scores only
the observations of non-zero probability (``obs_support`` in :func:`point_backup`;
at most 3 per belief and action on TagAvoid, so the trajectory backup does a
fraction of the dense work), and a dense model whose rows of ``T`` have few
successors is solved as successor lists (:func:`with_successor_lists`), so a
prediction costs its successors rather than ``S``.

Belief and vector arrays are padded to power-of-two capacities (padding rows are
copies of ``b0`` and of an existing vector, harmless duplicates), so the compiled
sweep is reused until a capacity doubles.

Two backends run this algorithm (``pbvi(..., backend=...)``): ``"xla"``, the
compiled kernels described above, and ``"numpy"``, the same steps as host array
operations in float64 (:func:`pbvi_host`), which compiles nothing; ``"auto"``
(default) takes numpy for small models and for models with sparse transitions up
to RockSample_7_8's size (:func:`choose_backend`), where a first solve would
otherwise wait mostly for the compiler.

Layout (the package's names are its public surface; the modules are internal):

- :mod:`.driver`: :func:`pbvi`, the loop of expansions and sweeps, and
  :func:`choose_backend`;
- :mod:`.host`: :func:`pbvi_host`, the NumPy backend, on :mod:`.hostmodel`'s
  dense or sparse host copy of the model;
- :mod:`.expansion`: the belief set (forward simulation, initial beliefs, keys,
  widths and the static sizes chosen from them);
- :mod:`.kernels`: the point-based backup and its gathers;
- :mod:`.sweep`: the Perseus sweep and the trajectory backup;
- :mod:`.bounds`: the blind-policy vectors, the FIB lookahead and the sawtooth rounds;
- :mod:`.structure`: the model's structure (transition groups, observations per
  state, successor and predecessor lists);
- :mod:`.buffers`: the vector set, its archive and the device buffers;
- :mod:`.compiles`: :class:`CompileCount`, the programs a solve builds.
"""
from __future__ import annotations

import jax

from pomdpjax.solvers.pbvi import kernels as _kernels
from pomdpjax.solvers.pbvi.bounds import blind_lower_bound
from pomdpjax.solvers.pbvi.compiles import CompileCount
from pomdpjax.solvers.pbvi.driver import DEFAULT_TIME_LIMIT, choose_backend, pbvi
from pomdpjax.solvers.pbvi.expansion import default_max_beliefs
from pomdpjax.solvers.pbvi.host import AUTO_MAX_SIZE, pbvi_host
from pomdpjax.solvers.pbvi.structure import observations_per_state, transition_groups

__all__ = ["pbvi", "DEFAULT_TIME_LIMIT", "blind_lower_bound", "point_backup",
           "default_max_beliefs", "transition_groups", "observations_per_state", "CompileCount",
           "choose_backend", "pbvi_host", "AUTO_MAX_SIZE"]

#: :func:`pomdpjax.solvers.pbvi.kernels.point_backup` as one program (its static
#: sizes as static arguments).
point_backup = jax.jit(_kernels.point_backup, static_argnames=("support", "obs_support", "groups",
                                                            "obs_per_state"))
