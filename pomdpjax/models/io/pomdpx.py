"""POMDPX (the XML format of APPL / SARSOP), flattened into a tabular model.

Supported: ``<Discount>``; ``<Variable>`` with ``<StateVar vnamePrev vnameCurr
fullyObs>``, ``<ObsVar vname>``, ``<ActionVar vname>``, ``<RewardVar vname>``
(values by ``<ValueEnum>`` or ``<NumValues>``, the latter named ``s0 s1 ...``);
``<InitialStateBelief>``, ``<StateTransitionFunction>`` and ``<ObsFunction>`` as
``<CondProb>`` and ``<RewardFunction>`` as ``<Func>`` (several are summed), each
with a ``<Parameter type="TBL">`` of ``<Entry>`` elements: ``<Instance>`` lists a
value, ``*`` (every value, the table is repeated) or ``-`` (every value, the
table enumerates them, last ``-`` fastest) for each parent and then for the
variable; ``<ProbTable>`` / ``<ValueTable>`` holds numbers, ``identity`` or
``uniform``. Later entries overwrite earlier ones; unset entries are 0. Decision
diagram parameters (``type="DD"``) are not supported.

Flattening: the flat state is the tuple of state variables in declaration order
(the first one varies slowest), ``S = prod |X_i|``; the flat observation is the
tuple of observation variables, then of the fully observable state variables
(``fullyObs="true"``) that are not *implied*. A fully observable variable is
implied, and left out of the observation, when its initial value is certain and
its transition is deterministic given the action and the previous values of
implied variables: its value is then a function of the action history, already
known to every belief (RockSample's robot position is such a variable). Leaving
it out is exact and keeps the observation space small.

Transitions are built per state variable (each ``CondProb`` may depend on the
action and previous state variables; parents in the current slice are not
supported) as successor lists whose product gives the flat successor lists, so
nothing of size ``S x S`` is formed for a sparse model. Rewards may depend on
the action, previous and current state variables and observation variables;
they are folded into their expectation as in the ``.pomdp`` reader.
"""
from __future__ import annotations

import re
from typing import Any

import numpy as np

from pomdpjax.models.sparse import sparse_from_triples
from pomdpjax.models.io.common import (DENSE_LIMIT, PomdpParseError, build_model, check_rows,
                                       fold_expectation, parse_xml, path_name, read_raw, use_sparse)

__all__ = ["read_pomdpx"]


def _tag(el) -> str:
    return el.tag


def _children(el, name):
    return [c for c in el if _tag(c) == name]


def _child(el, name):
    for c in el:
        if _tag(c) == name:
            return c
    return None


class _Var:
    def __init__(self, name: str, values: list[str], kind: str, prev: str | None = None,
                 fully_obs: bool = False):
        self.name, self.values, self.kind, self.prev, self.fully_obs = name, values, kind, prev, fully_obs
        self.index = {v: i for i, v in enumerate(values)}

    @property
    def n(self) -> int:
        return len(self.values)

    def lookup(self, tok: str) -> int | None:
        if tok in self.index:
            return self.index[tok]
        if re.fullmatch(r"\d+", tok) and int(tok) < self.n:
            return int(tok)
        return None


class _Reader:
    def __init__(self, text: str | bytes, path: str, renormalize: bool):
        self.path = path
        self.renormalize = renormalize
        self.root = parse_xml(text, path)
        if _tag(self.root) != "pomdpx":
            raise PomdpParseError(path, self.root.line, f"expected a <pomdpx> root element, found <{_tag(self.root)}>")

    def err(self, el, msg: str) -> PomdpParseError:
        return PomdpParseError(self.path, None if el is None else el.line, msg)

    # ----- variables ----------------------------------------------------------------
    def _values(self, el, name: str) -> list[str]:
        ve, nv = _child(el, "ValueEnum"), _child(el, "NumValues")
        if ve is not None:
            vals = (ve.text or "").split()
            if not vals:
                raise self.err(el, f"variable {name}: <ValueEnum> is empty")
            return vals
        if nv is not None:
            try:
                n = int((nv.text or "").strip())
            except ValueError:
                raise self.err(nv, f"variable {name}: <NumValues> expects a positive integer") from None
            if n <= 0:
                raise self.err(nv, f"variable {name}: <NumValues> expects a positive integer, got {n}")
            prefix = {"ActionVar": "a", "ObsVar": "o"}.get(_tag(el), "s")
            return [f"{prefix}{i}" for i in range(n)]
        raise self.err(el, f"variable {name}: expected <ValueEnum> or <NumValues>")

    def read_variables(self):
        var_el = _child(self.root, "Variable")
        if var_el is None:
            raise PomdpParseError(self.path, None, "missing <Variable> section")
        self.state_vars: list[_Var] = []
        self.obs_vars: list[_Var] = []
        self.action_var: _Var | None = None
        self.reward_vars: set[str] = set()
        self.by_name: dict[str, tuple[str, _Var]] = {}
        for el in var_el:
            t = _tag(el)
            if t == "StateVar":
                prev, curr = el.get("vnamePrev"), el.get("vnameCurr")
                if not prev or not curr:
                    raise self.err(el, "<StateVar> needs vnamePrev and vnameCurr attributes")
                fo = (el.get("fullyObs") or "false").strip().lower() == "true"
                v = _Var(curr, self._values(el, curr), "state", prev, fo)
                self.state_vars.append(v)
                self.by_name[prev] = ("prev", v)
                self.by_name[curr] = ("curr", v)
            elif t == "ObsVar":
                name = el.get("vname")
                if not name:
                    raise self.err(el, "<ObsVar> needs a vname attribute")
                v = _Var(name, self._values(el, name), "obs")
                self.obs_vars.append(v)
                self.by_name[name] = ("obs", v)
            elif t == "ActionVar":
                name = el.get("vname")
                if not name:
                    raise self.err(el, "<ActionVar> needs a vname attribute")
                if self.action_var is not None:
                    raise self.err(el, "more than one <ActionVar>: expected exactly one")
                self.action_var = _Var(name, self._values(el, name), "action")
                self.by_name[name] = ("action", self.action_var)
            elif t == "RewardVar":
                self.reward_vars.add(el.get("vname") or "")
        if not self.state_vars:
            raise self.err(var_el, "<Variable> declares no <StateVar>")
        if self.action_var is None:
            raise self.err(var_el, "<Variable> declares no <ActionVar>")
        if not self.obs_vars:
            raise self.err(var_el, "<Variable> declares no <ObsVar>")
        sizes = [v.n for v in self.state_vars]
        self.S = int(np.prod(sizes))
        self.A = self.action_var.n
        self.strides = [int(np.prod(sizes[i + 1:])) for i in range(len(sizes))]
        s = np.arange(self.S)
        self.state_vals = {v.name: (s // st) % v.n for v, st in zip(self.state_vars, self.strides)}

    # ----- tables -------------------------------------------------------------------
    def read_table(self, el, is_prob: bool):
        """Parse a <CondProb> / <Func>: (var names, parent names, dense factor array).

        The factor has one axis per parent, then (CondProb) one per variable.
        """
        kind = "CondProb" if is_prob else "Func"
        var_el, par_el, param = _child(el, "Var"), _child(el, "Parent"), _child(el, "Parameter")
        if var_el is None or param is None:
            raise self.err(el, f"<{kind}> needs <Var> and <Parameter>")
        vars_ = (var_el.text or "").split()
        parents = (par_el.text or "").split() if par_el is not None else []
        if parents == ["null"]:
            parents = []
        ptype = (param.get("type") or "TBL").strip()
        if ptype != "TBL":
            raise self.err(param, f"<{kind}> {' '.join(vars_)}: Parameter type {ptype!r} is not "
                                  "supported: expected type=\"TBL\"")
        dims_names = parents + (vars_ if is_prob else [])
        dims = []
        for nm in dims_names:
            if nm not in self.by_name:
                raise self.err(par_el if nm in parents else var_el,
                               f"<{kind}> {' '.join(vars_)}: unknown variable {nm!r}")
            dims.append(self.by_name[nm][1])
        if not is_prob and not all(v in self.reward_vars for v in vars_):
            raise self.err(var_el, f"<Func> {' '.join(vars_)}: expected a <RewardVar>")
        shape = tuple(d.n for d in dims)
        F = np.zeros(shape, np.float64)
        table_tag = "ProbTable" if is_prob else "ValueTable"
        nvar = len(vars_) if is_prob else 0
        for entry in _children(param, "Entry"):
            inst_el, tab_el = _child(entry, "Instance"), _child(entry, table_tag)
            if inst_el is None or tab_el is None:
                raise self.err(entry, f"<Entry> of {' '.join(vars_)}: expected <Instance> and <{table_tag}>")
            inst = (inst_el.text or "").split()
            if len(inst) != len(dims):
                raise self.err(inst_el, f"<Instance> {' '.join(inst)!r} of {' '.join(vars_)}: expected "
                                        f"{len(dims)} values ({' '.join(dims_names)}), found {len(inst)}")
            idx, dash = [], []
            for k, (tok, d) in enumerate(zip(inst, dims)):
                if tok in ("*", "-"):
                    idx.append(slice(None))
                    if tok == "-":
                        dash.append(k)
                else:
                    v = d.lookup(tok)
                    if v is None:
                        raise self.err(inst_el, f"<Instance> of {' '.join(vars_)}: {tok!r} is not a "
                                                f"value of {dims_names[k]} (expected one of "
                                                f"{' '.join(d.values[:8])}{' ...' if d.n > 8 else ''}, "
                                                "'*' or '-')")
                    idx.append(v)
            free = [k for k, t in enumerate(inst) if t in ("*", "-")]
            target_shape = tuple(shape[k] for k in free)
            words = (tab_el.text or "").split()
            if words == ["identity"]:
                if len(dash) < 2 or int(np.prod([shape[k] for k in dash[:-1]])) != shape[dash[-1]]:
                    raise self.err(tab_el, f"<{table_tag}> identity of {' '.join(vars_)} needs '-' "
                                           "positions forming a square matrix")
                n = shape[dash[-1]]
                vals = np.eye(n).reshape([shape[k] for k in dash])
            elif words == ["uniform"]:
                if not is_prob:
                    raise self.err(tab_el, "'uniform' is only allowed in a <ProbTable>")
                var_size = int(np.prod(shape[len(shape) - nvar:]))
                F[tuple(idx)] = 1.0 / var_size
                continue
            else:
                try:
                    vals = np.array([float(w) for w in words], np.float64)
                except ValueError:
                    bad = next(w for w in words if not _is_float(w))
                    raise self.err(tab_el, f"<{table_tag}> of {' '.join(vars_)}: {bad!r} is not a number "
                                           "(expected numbers, 'identity' or 'uniform')") from None
                want = int(np.prod([shape[k] for k in dash]))
                if vals.size == 1:
                    F[tuple(idx)] = vals[0]
                    continue
                if vals.size != want:
                    raise self.err(tab_el, f"<{table_tag}> of {' '.join(vars_)} for <Instance> "
                                           f"{' '.join(inst)!r}: expected {want} numbers (one per "
                                           f"combination of the '-' positions), found {vals.size}")
                vals = vals.reshape([shape[k] for k in dash])
            # place the '-' axes among the free axes, broadcasting over the '*' ones
            full = [shape[k] if k in dash else 1 for k in free]
            F[tuple(idx)] = np.broadcast_to(vals.reshape(full), target_shape)
        return vars_, parents, F

    def gather(self, F: np.ndarray, names: list[str], a=None, s=None, s2=None, o=None) -> np.ndarray:
        """Evaluate factor ``F`` (axes ``names``) at broadcastable flat indices.

        ``a``: action indices; ``s``: flat previous states; ``s2``: flat current
        states; ``o``: flat observation indices. Returns the broadcast shape plus
        any trailing axes of F not named.
        """
        idx = []
        for nm in names:
            role, v = self.by_name[nm]
            if role == "action":
                src = a
            elif role == "prev":
                src = None if s is None else self.state_vals[v.name][s]
            elif role == "curr":
                src = None if s2 is None else self.state_vals[v.name][s2]
            else:
                src = None if o is None else self.obs_vals[nm][o]
            if src is None:
                raise PomdpParseError(self.path, None, f"variable {nm} ({role}) cannot be a parent here")
            idx.append(src)
        return F[tuple(np.broadcast_arrays(*idx))] if idx else F

    # ----- model ---------------------------------------------------------------------
    def read(self, sparse_opt, dense_limit, detect_terminal):
        """Read the whole file into a model: discount, variables, then the four parts."""
        discount = self._read_discount()
        self.read_variables()
        b0 = self._read_initial_belief()
        ns, P, trans = self._read_transitions()
        O, extra, oar = self._read_observations(trans, b0)
        sparse = use_sparse(self.A, self.S, sparse_opt, dense_limit)
        R = self._read_rewards(ns, O, oar, sparse)
        names = self._names(extra)
        if sparse:
            R = fold_expectation(R, P)
            return build_model(self.path, sparse=True, T=None, coo=(ns, P), O=O, R=R, b0=b0,
                               discount=discount, terminal=None, detect_terminal=detect_terminal, **names)
        T = np.zeros((self.A, self.S, self.S))
        ia, is_, _ = np.indices(ns.shape)
        np.add.at(T, (ia, is_, ns), P)
        return build_model(self.path, sparse=False, T=T, coo=None, O=O, R=R + 0.0, b0=b0,
                           discount=discount, terminal=None, detect_terminal=detect_terminal, **names)

    def _read_discount(self) -> float:
        """<Discount>: a number in (0, 1]."""
        disc_el = _child(self.root, "Discount")
        if disc_el is None:
            raise PomdpParseError(self.path, None, "missing <Discount>")
        try:
            discount = float((disc_el.text or "").strip())
        except ValueError:
            raise self.err(disc_el, "<Discount> expects a number in (0, 1]") from None
        if not (0.0 < discount <= 1.0):
            raise self.err(disc_el, f"<Discount> {discount} is out of range: expected (0, 1]")
        return discount

    def _read_initial_belief(self) -> np.ndarray:
        """<InitialStateBelief>: the product of its factors over the joint states, [S]."""
        S = self.S
        isb = _child(self.root, "InitialStateBelief")
        if isb is None:
            raise PomdpParseError(self.path, None, "missing <InitialStateBelief>")
        b0 = np.ones(S)
        covered = set()
        for cp in _children(isb, "CondProb"):
            vars_, parents, F = self.read_table(cp, True)
            names = parents + vars_
            for nm in names:
                if self.by_name[nm][0] not in ("prev", "curr"):
                    raise self.err(_child(cp, "Var"), f"<InitialStateBelief>: {nm} is not a state variable")
            F = self._check(F, f"<InitialStateBelief> {' '.join(vars_)}", parents, len(vars_))
            covered.update(self.by_name[v][1].name for v in vars_)
            idx = tuple(self.state_vals[self.by_name[nm][1].name] for nm in names)
            b0 = b0 * F[idx]
        missing = [v.prev for v in self.state_vars if v.name not in covered]
        if missing:
            raise self.err(isb, f"<InitialStateBelief> gives no distribution for {', '.join(missing)}")
        return b0

    def _read_transitions(self):
        """<StateTransitionFunction>, one state variable at a time.

        Returns (ns [A, S, K] successor indices, P [A, S, K] their probabilities,
        the per-variable factors by name).
        """
        A, S = self.A, self.S
        ar = np.arange(A)
        stf = _child(self.root, "StateTransitionFunction")
        if stf is None:
            raise PomdpParseError(self.path, None, "missing <StateTransitionFunction>")
        trans: dict[str, tuple[list[str], np.ndarray]] = {}
        for cp in _children(stf, "CondProb"):
            vars_, parents, F = self.read_table(cp, True)
            if len(vars_) != 1 or self.by_name.get(vars_[0], ("",))[0] != "curr":
                raise self.err(_child(cp, "Var"), f"<StateTransitionFunction>: <Var> {' '.join(vars_)!r} "
                                                  "must be one current-slice state variable (vnameCurr)")
            for p in parents:
                if self.by_name[p][0] not in ("action", "prev"):
                    raise self.err(_child(cp, "Parent"), f"<StateTransitionFunction> {vars_[0]}: parent "
                                   f"{p} is not supported (expected the action and previous-slice "
                                   "state variables)")
            if vars_[0] in trans:
                raise self.err(_child(cp, "Var"), f"<StateTransitionFunction>: {vars_[0]} is given twice")
            trans[vars_[0]] = (parents, self._check(F, f"<StateTransitionFunction> {vars_[0]}", parents, 1))
        missing = [v.name for v in self.state_vars if v.name not in trans]
        if missing:
            raise self.err(stf, f"<StateTransitionFunction> gives no distribution for {', '.join(missing)}")
        ns = np.zeros((A, S, 1), np.int64)
        P = np.ones((A, S, 1))
        for v, stride in zip(self.state_vars, self.strides):
            parents, F = trans[v.name]
            # pack the non-zero entries of each row of the factor (over its own parent
            # space, which is small) into Kj slots, then look the rows up per (a, s)
            nz = F > 0
            Kj = max(int(nz.sum(-1).max()), 1)
            pos = np.nonzero(nz)
            rank = np.cumsum(nz, axis=-1)[pos] - 1
            f_order = np.zeros(F.shape[:-1] + (Kj,), np.int64)
            f_order[pos[:-1] + (rank,)] = pos[-1]
            f_p = np.take_along_axis(F, f_order, axis=-1) * (np.arange(Kj) < nz.sum(-1)[..., None])
            grid = dict(a=ar[:, None], s=np.arange(S)[None, :])
            order = np.broadcast_to(self.gather(f_order, parents, **grid), (A, S, Kj))
            pj = np.broadcast_to(self.gather(f_p, parents, **grid), (A, S, Kj))
            ns = (ns[..., :, None] + order[..., None, :] * stride).reshape(A, S, -1)
            P = (P[..., :, None] * pj[..., None, :]).reshape(A, S, -1)
        # re-pack: the product of the per-variable lists can hold more slots than any
        # row needs (padding times padding); this also orders successors by index
        ia, is_, ik = np.nonzero(P > 0)
        ns, P = sparse_from_triples(A, S, ia, is_, ns[ia, is_, ik], P[ia, is_, ik])
        return ns, P, trans

    def _read_observations(self, trans, b0):
        """<ObsFunction>, plus the fully observable state variables the file implies.

        Returns (O [A, S', Ob], the extra observed state variables, arange(Ob)).
        """
        A, S = self.A, self.S
        ar = np.arange(A)
        implied = self._implied(trans, b0)
        extra = [v for v in self.state_vars if v.fully_obs and v.name not in implied]
        obs_sizes = [v.n for v in self.obs_vars] + [v.n for v in extra]
        Ob = int(np.prod(obs_sizes))
        ostr = [int(np.prod(obs_sizes[i + 1:])) for i in range(len(obs_sizes))]
        oar = np.arange(Ob)
        self.obs_vals = {v.name: (oar // st) % v.n for v, st in zip(self.obs_vars, ostr)}
        of = _child(self.root, "ObsFunction")
        if of is None:
            raise PomdpParseError(self.path, None, "missing <ObsFunction>")
        obs_f: dict[str, tuple[list[str], np.ndarray]] = {}
        for cp in _children(of, "CondProb"):
            vars_, parents, F = self.read_table(cp, True)
            if len(vars_) != 1 or self.by_name.get(vars_[0], ("",))[0] != "obs":
                raise self.err(_child(cp, "Var"), f"<ObsFunction>: <Var> {' '.join(vars_)!r} must be one "
                                                  "observation variable")
            for p in parents:
                if self.by_name[p][0] not in ("action", "curr"):
                    raise self.err(_child(cp, "Parent"), f"<ObsFunction> {vars_[0]}: parent {p} is not "
                                   "supported (expected the action and current-slice state variables)")
            obs_f[vars_[0]] = (parents, self._check(F, f"<ObsFunction> {vars_[0]}", parents, 1))
        missing = [v.name for v in self.obs_vars if v.name not in obs_f]
        if missing:
            raise self.err(of, f"<ObsFunction> gives no distribution for {', '.join(missing)}")
        O = np.ones((A, S, Ob))
        s2 = np.arange(S)[None, :, None]
        for v, st in zip(self.obs_vars, ostr):
            parents, F = obs_f[v.name]
            cond = np.broadcast_to(self.gather(F, parents, a=ar[:, None], s2=np.arange(S)[None, :]), (A, S, v.n))
            O = O * cond[:, :, self.obs_vals[v.name]]
        for v, st in zip(extra, ostr[len(self.obs_vars):]):
            O = O * (self.state_vals[v.name][s2] == (oar // st) % v.n)
        return O, extra, oar

    def _read_rewards(self, ns, O, oar, sparse: bool) -> np.ndarray:
        """<RewardFunction>: the sum of its <Func> tables, expected over observations.

        Returns R over (a, s, successor slot) when sparse, else over (a, s, s').
        """
        A, S = self.A, self.S
        ar = np.arange(A)
        rf = _child(self.root, "RewardFunction")
        funcs = [] if rf is None else [self.read_table(fn, False)[1:] for fn in _children(rf, "Func")]
        qa, qs = ar[:, None, None], np.arange(S)[None, :, None]
        qt = ns if sparse else np.arange(S)[None, None, :]
        R = np.zeros(np.broadcast_shapes(qa.shape, qs.shape, qt.shape))
        for parents, F in funcs:
            roles = {self.by_name[p][0] for p in parents}
            if "obs" in roles:
                val = self.gather(F, parents, a=qa[..., None], s=qs[..., None], s2=qt[..., None],
                                  o=oar[None, None, None, :])
                Oq = O[qa, qt]                         # [A, S, K or S', Ob]
                R = R + fold_expectation(*np.broadcast_arrays(val, Oq))
            else:
                R = R + self.gather(F, parents, a=qa, s=qs, s2=qt)
        return R

    def _check(self, F, what, parents, nvar):
        """Validate a CondProb factor: rows over its variable axes sum to 1."""
        lead = F.shape[:F.ndim - nvar]
        flat = F.reshape(lead + (-1,))
        labels = parents
        names = [self.by_name[p][1].values for p in parents]
        flat = check_rows(self.path, what, flat, labels, names, self.renormalize)
        return flat.reshape(F.shape)

    def _implied(self, trans, b0) -> set[str]:
        """Fully observable variables whose value is a function of the action history."""
        implied: set[str] = set()
        cands = [v for v in self.state_vars if v.fully_obs]
        changed = True
        while changed:
            changed = False
            for v in cands:
                if v.name in implied:
                    continue
                marg = np.bincount(self.state_vals[v.name], weights=b0, minlength=v.n)
                if np.count_nonzero(marg > 1e-12) != 1:
                    continue
                parents, F = trans[v.name]
                ok_par = all(self.by_name[p][0] == "action" or
                             (self.by_name[p][0] == "prev" and self.by_name[p][1].name in implied | {v.name})
                             for p in parents)
                if ok_par and np.all((F == 0) | (F == 1)):
                    implied.add(v.name)
                    changed = True
        return implied

    def _names(self, extra) -> dict:
        sv = self.state_vars
        if len(sv) == 1:
            state_names = tuple(sv[0].values)
        elif self.S <= 100_000:
            cols = [np.array(v.values, dtype=object)[self.state_vals[v.name]] for v in sv]
            state_names = tuple(".".join(parts) for parts in zip(*cols))
        else:
            state_names = None
        ov = list(self.obs_vars) + list(extra)
        sizes = [v.n for v in ov]
        n = int(np.prod(sizes))
        o = np.arange(n)
        cols = [np.array(v.values, dtype=object)[(o // int(np.prod(sizes[i + 1:]))) % v.n]
                for i, v in enumerate(ov)]
        obs_names = tuple(".".join(parts) for parts in zip(*cols))
        return dict(state_names=state_names, action_names=tuple(self.action_var.values), obs_names=obs_names)


def _is_float(w: str) -> bool:
    try:
        float(w)
    except ValueError:
        return False
    return True


def read_pomdpx(path_or_file: Any, renormalize: bool = False, *, sparse: bool | None = None,
                dense_limit: int = DENSE_LIMIT, detect_terminal: bool = True):
    """Read a POMDPX file and flatten it into a tabular model (see the module doc).

    Args:
      path_or_file: a path or an open file.
      renormalize: rescale conditional probability rows that do not sum to 1
        (beyond 1e-6) instead of rejecting them.
      sparse: force the sparse (True) or dense (False) model; default by size.
      dense_limit: ``A * S * S`` above which the model is sparse (2**24).
      detect_terminal: mark absorbing zero-reward states terminal.

    Returns:
      :class:`TabularPOMDP` or :class:`SparseTabularPOMDP`. State names are the
      variable values joined by ``.`` (the value itself for one variable), action
      names the action variable's values, observation names likewise.

    Raises:
      PomdpParseError: malformed XML or tables; names the file, the line where it
        can be found, the variable and what was expected.
    """
    name = path_name(path_or_file)
    return _Reader(read_raw(path_or_file), name, renormalize).read(sparse, dense_limit, detect_terminal)
