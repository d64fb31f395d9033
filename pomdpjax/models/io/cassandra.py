"""Cassandra's ``.pomdp`` format: reader and writer.

The grammar (Cassandra's pomdp-solve, as used by the examples shipped with
SARSOP)::

    discount: <float>
    values: reward | cost
    states: <count> | <name> <name> ...
    actions: <count> | <name> ...
    observations: <count> | <name> ...
    start: <S probabilities> | <state> | uniform
    start include: <state> ...          # uniform over these
    start exclude: <state> ...          # uniform over the others
    T: <a> : <s> : <s'> <prob>
    T: <a> : <s>        <S probabilities> | uniform | reset
    T: <a>              <S x S probabilities> | identity | uniform | reset
    O: <a> : <s'> : <o> <prob>
    O: <a> : <s'>       <O probabilities> | uniform
    O: <a>              <S x O probabilities> | uniform
    R: <a> : <s> : <s'> : <o> <value>
    R: <a> : <s> : <s'> <O values>
    R: <a> : <s>        <S x O values>

Indices are names, numbers or ``*`` (every value); later entries overwrite
earlier ones; ``#`` starts a comment; line breaks are plain whitespace (an entry
may span lines). ``reset`` sets the row(s) to the start distribution. Unset
entries are 0; a missing ``start`` is uniform.

Rewards: the format's ``R(a, s, s', o)`` depends on the observation. pomdpjax
models take ``R(s, a, s')``, so the reader folds in the expectation over the
observation, ``R(a, s, s') = sum_o O(o | a, s') R(a, s, s', o)``, which leaves
every value function unchanged. With ``values: cost`` the numbers are costs and
the rewards are their negation.

Size: a model whose dense ``T`` would have more than
:data:`~pomdpjax.models.io.common.DENSE_LIMIT` entries is read as a
:class:`~pomdpjax.models.sparse.SparseTabularPOMDP` (``sparse=True/False``
overrides); its transition entries are collected as coordinates (later entries
win) and its rewards are folded into ``R(a, s)``.

Terminal states: the format has none. The writer records a model's terminal
states in a comment line ``# pomdpjax-terminal: <state> ...`` that other readers
ignore and this one reads back; without it, states that every action keeps in
place with probability 1 and reward 0 are marked terminal (their value is 0
whatever follows, so nothing changes but the runner stopping there).
"""
from __future__ import annotations

import os
import re
from typing import Any, Sequence

import numpy as np

from pomdpjax.models.io.common import (DENSE_LIMIT, PomdpParseError, build_model, check_rows,
                                       fold_expectation, path_name, read_text, use_sparse)
from pomdpjax.models.sparse import SparseTabularPOMDP, sparse_from_triples
from pomdpjax.models.tabular import TabularPOMDP

__all__ = ["read_pomdp", "write_pomdp"]

_TOKEN = re.compile(r":|[^\s:]+")
_KEYWORDS = {"discount", "values", "states", "actions", "observations", "start", "T", "O", "R"}
_TERMINAL_TAG = "pomdpjax-terminal:"
_R4_LIMIT = 2**26      # dense R[A, S, S', O] entries allowed for observation-dependent rewards


def _is_number(tok: str) -> bool:
    try:
        float(tok)
    except ValueError:
        return False
    return True


class _Parser:
    """Recursive descent over ``(token, line)`` pairs."""

    def __init__(self, text: str, path: str, renormalize: bool, sparse: bool | None,
                 dense_limit: int, detect_terminal: bool):
        self.path = path
        self.renormalize = renormalize
        self.sparse_opt = sparse
        self.dense_limit = dense_limit
        self.detect_terminal = detect_terminal
        toks: list[str] = []
        lines: list[int] = []
        self.terminal_names: list[str] | None = None
        for lineno, raw in enumerate(text.splitlines(), start=1):
            body, hash_, comment = raw.partition("#")
            if hash_ and comment.strip().startswith(_TERMINAL_TAG):
                names = comment.strip()[len(_TERMINAL_TAG):].split()
                self.terminal_names = (self.terminal_names or []) + names
                self.terminal_line = lineno
            for t in _TOKEN.findall(body):
                toks.append(t)
                lines.append(lineno)
        self.toks = toks
        self.lines = lines
        self.n = len(toks)
        self.i = 0
        self.last_line = lines[-1] if lines else 1
        self.discount: float | None = None
        self.cost = False
        self.names: dict[str, list[str] | None] = {}
        self.sizes: dict[str, int] = {}
        self.index: dict[str, dict[str, int]] = {}
        self.b0: np.ndarray | None = None

    # ----- token helpers ----------------------------------------------------------
    def error(self, msg: str, at: int | None = None):
        at = self.i if at is None else at
        line = self.lines[at] if at < self.n else self.last_line
        return PomdpParseError(self.path, line, msg)

    def peek(self, k: int = 0) -> str | None:
        j = self.i + k
        return self.toks[j] if j < self.n else None

    def take(self, what: str) -> str:
        if self.i >= self.n:
            raise self.error(f"unexpected end of file: expected {what}")
        t = self.toks[self.i]
        self.i += 1
        return t

    def expect(self, tok: str, what: str | None = None) -> None:
        got = self.peek()
        if got != tok:
            shown = "end of file" if got is None else repr(got)
            raise self.error(f"expected {what or repr(tok)}, found {shown}")
        self.i += 1

    def at_statement_start(self, j: int) -> bool:
        """Whether token ``j`` begins a new statement (a keyword followed by ':')."""
        if j >= self.n:
            return True
        t = self.toks[j]
        if t not in _KEYWORDS:
            return False
        if t == "start" and j + 1 < self.n and self.toks[j + 1] in ("include", "exclude"):
            return True
        return j + 1 < self.n and self.toks[j + 1] == ":"

    def take_list(self) -> list[str]:
        """Tokens up to the next statement (names or numbers)."""
        out = []
        while not self.at_statement_start(self.i):
            t = self.toks[self.i]
            if t == ":":
                prev = self.toks[self.i - 1]
                raise self.error(f"unexpected {prev!r} followed by ':': expected one of discount:, "
                                 "values:, states:, actions:, observations:, start:, T:, O:, R:",
                                 self.i - 1)
            out.append(t)
            self.i += 1
        return out

    def take_numbers(self) -> tuple[np.ndarray, int]:
        """Consecutive number tokens as float64; returns them and the first token index."""
        start = self.i
        j = start
        while j < self.n and _is_number(self.toks[j]):
            j += 1
        self.i = j
        return np.array([float(t) for t in self.toks[start:j]], dtype=np.float64), start

    def take_number(self, what: str) -> float:
        t = self.peek()
        if t is None or not _is_number(t):
            shown = "end of file" if t is None else repr(t)
            raise self.error(f"expected {what}, found {shown}")
        self.i += 1
        return float(t)

    def take_index(self, kind: str) -> int | None:
        """A value of ``kind`` ('states', 'actions', 'observations'): index, or None for '*'."""
        t = self.take(f"a {kind[:-1]}")
        n = self.sizes[kind]
        if t == "*":
            return None
        if t in self.index[kind]:
            return self.index[kind][t]
        if re.fullmatch(r"\d+", t):
            v = int(t)
            if v >= n:
                raise self.error(f"{kind[:-1]} index {v} is out of range: expected [0, {n})", self.i - 1)
            return v
        names = self.names[kind]
        hint = f"one of {', '.join(names[:6])}{', ...' if len(names) > 6 else ''}, " if names else ""
        raise self.error(f"unknown {kind[:-1]} {t!r}: expected {hint}an index in [0, {n}) or '*'",
                         self.i - 1)

    # ----- preamble -------------------------------------------------------------
    def parse(self):
        while self.i < self.n:
            t = self.peek()
            if t in ("T", "O", "R"):
                self.require_sizes(t)
                getattr(self, f"stmt_{t}")()
            elif t == "start":
                self.require_sizes("start")
                self.stmt_start()
            elif t in ("discount", "values", "states", "actions", "observations"):
                if hasattr(self, "T"):
                    raise self.error(f"'{t}:' must come before the first T:, O: or R: entry")
                getattr(self, f"pre_{t}")()
            else:
                raise self.error(f"expected one of discount:, values:, states:, actions:, "
                                 f"observations:, start:, T:, O:, R:; found {t!r}")
        if not hasattr(self, "T"):
            self.require_sizes("end of file")
        return self.finish()

    def pre_discount(self):
        self.take("discount")
        self.expect(":")
        d = self.take_number("a discount factor in (0, 1]")
        if not (0.0 < d <= 1.0):
            raise self.error(f"discount {d} is out of range: expected a number in (0, 1]", self.i - 1)
        self.discount = d

    def pre_values(self):
        self.take("values")
        self.expect(":")
        v = self.take("'reward' or 'cost'")
        if v not in ("reward", "cost"):
            raise self.error(f"values: expected 'reward' or 'cost', found {v!r}", self.i - 1)
        self.cost = v == "cost"

    def _pre_list(self, kind: str):
        self.take(kind)
        self.expect(":")
        start = self.i
        items = self.take_list()
        if not items:
            raise self.error(f"{kind}: expected a count or a list of names", start)
        if len(items) == 1 and re.fullmatch(r"\d+", items[0]):
            n = int(items[0])
            if n <= 0:
                raise self.error(f"{kind}: expected a positive count, found {n}", start)
            self.names[kind], self.sizes[kind], self.index[kind] = None, n, {}
        else:
            if len(set(items)) != len(items):
                dup = next(x for x in items if items.count(x) > 1)
                raise self.error(f"{kind}: name {dup!r} appears twice", start)
            self.names[kind], self.sizes[kind] = items, len(items)
            self.index[kind] = {x: k for k, x in enumerate(items)}

    def pre_states(self):
        self._pre_list("states")

    def pre_actions(self):
        self._pre_list("actions")

    def pre_observations(self):
        self._pre_list("observations")

    def require_sizes(self, what: str):
        if hasattr(self, "T"):
            return
        for kind in ("states", "actions", "observations"):
            if kind not in self.sizes:
                raise self.error(f"'{kind}:' must be declared before {what}")
        if self.discount is None:
            raise self.error(f"'discount:' must be declared before {what}")
        A, S, Ob = self.sizes["actions"], self.sizes["states"], self.sizes["observations"]
        self.A, self.S, self.Ob = A, S, Ob
        self.sparse = use_sparse(A, S, self.sparse_opt, self.dense_limit)
        if self.sparse:
            self.T = []           # COO blocks (a, s, s', p, seq), later blocks win
            self.T_clear = []     # (row keys a * S + s, seq): rows reset to 0 at seq
        else:
            self.T = np.zeros((A, S, S), np.float64)
        if A * S * Ob > 2**28:
            raise self.error(f"O[A={A}, S={S}, O={Ob}] has more than 2**28 entries: too large")
        self.O = np.zeros((A, S, Ob), np.float64)
        self.R3 = None if self.sparse else np.zeros((A, S, S), np.float64)
        self.R4 = None
        self.Rlog: list = []      # sparse: (a, s, s', o, values) statements in order
        if self.b0 is None:
            self.b0 = np.full(S, 1.0 / S)

    # ----- start ------------------------------------------------------------------
    def stmt_start(self):
        first = self.i
        self.take("start")
        mode = None
        if self.peek() in ("include", "exclude"):
            mode = self.take("include or exclude")
        self.expect(":", "':' after start")
        S = self.S
        items_at = self.i
        items = self.take_list()
        if mode is not None:
            if not items:
                raise self.error(f"start {mode}: expected a list of states", items_at)
            self.i = items_at
            sel = np.zeros(S, bool)
            for _ in items:
                k = self.take_index("states")
                if k is None:
                    sel[:] = True
                else:
                    sel[k] = True
            if mode == "exclude":
                sel = ~sel
            if not sel.any():
                raise self.error("start exclude: excludes every state", first)
            self.b0 = sel / sel.sum()
            return
        if items == ["uniform"] or (S == 1 and len(items) == 1):
            self.b0 = np.full(S, 1.0 / S)
            return
        if len(items) == 1 and (
                items[0] in self.index["states"] or re.fullmatch(r"\d+", items[0])):
            self.i = items_at
            k = self.take_index("states")
            self.b0 = np.zeros(S)
            if k is None:
                self.b0[:] = 1.0 / S
            else:
                self.b0[k] = 1.0
            return
        bad = [t for t in items if not _is_number(t)]
        if bad or len(items) != S:
            what = f"found {bad[0]!r}" if bad else f"found {len(items)} numbers"
            raise self.error(f"start: expected {S} probabilities, a state, 'uniform', "
                             f"'include:' or 'exclude:'; {what}", items_at)
        b0 = np.array([float(t) for t in items])
        self.b0 = check_rows(self.path, f"start (line {self.lines[first]})", b0, (), (),
                             self.renormalize)

    # ----- T ------------------------------------------------------------------------
    def _sel(self, k: int | None, n: int) -> np.ndarray:
        return np.arange(n) if k is None else np.array([k])

    def _assign_T(self, a, s, s2, values):
        """T[a, s, s'] = values (broadcast over the selections; None means every value).

        Sparse mode logs coordinate blocks. A block that sets whole rows (``s'`` is
        ``*`` or a row/matrix form) first clears those rows, so it only needs its
        non-zero entries; single entries are logged as they are (a 0 overwrites).
        """
        if not self.sparse:
            ia = slice(None) if a is None else a
            is_ = slice(None) if s is None else s
            is2 = slice(None) if s2 is None else s2
            self.T[ia, is_, is2] = values
            return
        A, S = self.A, self.S
        seq = len(self.T_clear) + len(self.T)
        aa, ss, tt = np.meshgrid(self._sel(a, A), self._sel(s, S), self._sel(s2, S), indexing="ij")
        vals = np.broadcast_to(np.asarray(values, np.float64), aa.shape)
        if s2 is None:
            rows = (aa[..., 0] * S + ss[..., 0]).ravel()
            self.T_clear.append((rows, seq))
            nz = vals != 0
            block = (aa[nz], ss[nz], tt[nz], vals[nz])
        else:
            block = (aa.ravel(), ss.ravel(), tt.ravel(), vals.ravel())
        self.T.append(block + (np.full(block[0].shape, seq, np.int64),))

    def stmt_T(self):
        first = self.i
        self.take("T")
        self.expect(":")
        a = self.take_index("actions")
        S = self.S
        if self.peek() == ":":
            self.i += 1
            s = self.take_index("states")
            if self.peek() == ":":
                self.i += 1
                s2 = self.take_index("states")
                p = self.take_number("a transition probability")
                self._assign_T(a, s, s2, p)
                return
            kw = self.peek()
            if kw == "uniform":
                self.i += 1
                self._assign_T(a, s, None, np.full(S, 1.0 / S))
            elif kw == "reset":
                self.i += 1
                self._assign_T(a, s, None, self.b0)
            else:
                row, at = self.take_numbers()
                if row.size != S:
                    raise self.error(f"T: <action> : <state> expects a row of {S} probabilities, "
                                     f"'uniform' or 'reset'; found {row.size} numbers", at)
                self._assign_T(a, s, None, row)
            return
        kw = self.peek()
        if kw == "identity":
            self.i += 1
            self._assign_T(a, None, None, np.eye(S))
        elif kw == "uniform":
            self.i += 1
            self._assign_T(a, None, None, np.full((S, S), 1.0 / S))
        elif kw == "reset":
            self.i += 1
            self._assign_T(a, None, None, np.broadcast_to(self.b0, (S, S)))
        else:
            m, at = self.take_numbers()
            if m.size != S * S:
                raise self.error(f"T: <action> expects a {S}x{S} matrix ({S * S} probabilities), "
                                 f"'identity', 'uniform' or 'reset'; found {m.size} numbers", at)
            self._assign_T(a, None, None, m.reshape(S, S))

    # ----- O ------------------------------------------------------------------------
    def stmt_O(self):
        self.take("O")
        self.expect(":")
        a = self.take_index("actions")
        ia = slice(None) if a is None else a
        S, Ob = self.S, self.Ob
        if self.peek() == ":":
            self.i += 1
            s2 = self.take_index("states")
            is2 = slice(None) if s2 is None else s2
            if self.peek() == ":":
                self.i += 1
                o = self.take_index("observations")
                io_ = slice(None) if o is None else o
                self.O[ia, is2, io_] = self.take_number("an observation probability")
                return
            if self.peek() == "uniform":
                self.i += 1
                self.O[ia, is2, :] = 1.0 / Ob
            elif self.peek() == "reset":
                raise self.error("'reset' is only allowed in T: entries")
            else:
                row, at = self.take_numbers()
                if row.size != Ob:
                    raise self.error(f"O: <action> : <end-state> expects a row of {Ob} probabilities "
                                     f"or 'uniform'; found {row.size} numbers", at)
                self.O[ia, is2, :] = row
            return
        kw = self.peek()
        if kw == "uniform":
            self.i += 1
            self.O[ia] = 1.0 / Ob
        elif kw in ("reset", "identity") and not (kw == "identity" and S == Ob):
            raise self.error(f"'{kw}' is not allowed in O: entries" + (
                "" if kw == "reset" else f" (identity needs as many observations as states)"))
        elif kw == "identity":
            self.i += 1
            self.O[ia] = np.eye(S)
        else:
            m, at = self.take_numbers()
            if m.size != S * Ob:
                raise self.error(f"O: <action> expects a {S}x{Ob} matrix ({S * Ob} probabilities) "
                                 f"or 'uniform'; found {m.size} numbers", at)
            self.O[ia] = m.reshape(S, Ob)

    # ----- R ------------------------------------------------------------------------
    def stmt_R(self):
        self.take("R")
        self.expect(":")
        a = self.take_index("actions")
        self.expect(":", "':' and a start state (R: <action> : <start-state> ...)")
        s = self.take_index("states")
        S, Ob = self.S, self.Ob
        if self.peek() == ":":
            self.i += 1
            s2 = self.take_index("states")
            if self.peek() == ":":
                self.i += 1
                o = self.take_index("observations")
                v = self.take_number("a reward value")
                self._assign_R(a, s, s2, o, v)
                return
            row, at = self.take_numbers()
            if row.size != Ob:
                raise self.error(f"R: <action> : <start-state> : <end-state> expects a row of {Ob} "
                                 f"values; found {row.size} numbers", at)
            self._assign_R(a, s, s2, "row", row)
            return
        m, at = self.take_numbers()
        if m.size != S * Ob:
            raise self.error(f"R: <action> : <start-state> expects a {S}x{Ob} matrix ({S * Ob} "
                             f"values); found {m.size} numbers", at)
        self._assign_R(a, s, None, "matrix", m.reshape(S, Ob))

    def _assign_R(self, a, s, s2, o, values):
        """``o``: an observation index, None ('*'), 'row' (values[O]) or 'matrix' (values[S', O])."""
        if self.sparse:
            self.Rlog.append((a, s, s2, o, values))
            return
        ia = slice(None) if a is None else a
        is_ = slice(None) if s is None else s
        is2 = slice(None) if s2 is None else s2
        if o is None and self.R4 is None:
            self.R3[ia, is_, is2] = values
            return
        if self.R4 is None:     # first observation-dependent reward: go 4-d
            A, S, Ob = self.A, self.S, self.Ob
            if A * S * S * Ob > _R4_LIMIT:
                raise self.error(f"observation-dependent rewards need a dense R[A, S, S', O] of "
                                 f"{A * S * S * Ob:,} entries, more than {_R4_LIMIT:,}: not supported "
                                 "for a model this large (read it with sparse=True)")
            self.R4 = np.repeat(self.R3[..., None], Ob, axis=-1)
        if o is None:
            self.R4[ia, is_, is2, :] = values
        elif isinstance(o, str):
            self.R4[ia, is_, is2, :] = values      # row [O] or matrix [S', O]
        else:
            self.R4[ia, is_, is2, o] = values

    # ----- assembly --------------------------------------------------------------------
    def finish(self):
        A, S, Ob = self.A, self.S, self.Ob
        names = (self.names["states"], self.names["actions"], self.names["observations"])
        labels = {"T": ("action", "state"), "O": ("action", "end-state")}
        O = check_rows(self.path, "O", self.O, labels["O"], (names[1], names[0]), self.renormalize)
        sign = -1.0 if self.cost else 1.0
        terminal = self._terminal()
        if not self.sparse:
            T = check_rows(self.path, "T", self.T, labels["T"], (names[1], names[0]), self.renormalize)
            if self.R4 is not None:
                R = fold_expectation(self.R4, O[:, None, :, :])
            else:
                R = self.R3
            return build_model(self.path, sparse=False, T=T, coo=None, O=O, R=sign * R + 0.0,
                               b0=self.b0, discount=self.discount, terminal=terminal,
                               state_names=names[0], action_names=names[1], obs_names=names[2],
                               detect_terminal=self.detect_terminal)
        ns, P = self._resolve_T()
        P = check_rows(self.path, "T", P, labels["T"], (names[1], names[0]), self.renormalize)
        R = self._resolve_R(ns, P, O)
        return build_model(self.path, sparse=True, T=None, coo=(ns, P), O=O, R=sign * R + 0.0,
                           b0=self.b0, discount=self.discount, terminal=terminal,
                           state_names=names[0], action_names=names[1], obs_names=names[2],
                           detect_terminal=self.detect_terminal)

    def _terminal(self):
        if self.terminal_names is None:
            return None
        term = np.zeros(self.S, bool)
        for t in self.terminal_names:
            if t in self.index["states"]:
                term[self.index["states"][t]] = True
            elif re.fullmatch(r"\d+", t) and int(t) < self.S:
                term[int(t)] = True
            else:
                raise PomdpParseError(self.path, self.terminal_line,
                                      f"{_TERMINAL_TAG} unknown state {t!r}")
        return term

    def _resolve_T(self):
        A, S = self.A, self.S
        if not self.T:
            return sparse_from_triples(A, S, [], [], [], [])
        a, s, s2, p, seq = (np.concatenate([b[k] for b in self.T]) for k in range(5))
        cleared = np.full(A * S, -1, np.int64)
        for rows, q in self.T_clear:
            cleared[rows] = q            # blocks are in order: the last clear wins
        alive = seq >= cleared[a * S + s]
        a, s, s2, p = a[alive], s[alive], s2[alive], p[alive]
        key = (a * S + s) * S + s2
        # keep the last entry written for each (a, s, s'): unique on the reversed order
        _, last = np.unique(key[::-1], return_index=True)
        keep = key.size - 1 - last
        return sparse_from_triples(A, S, a[keep], s[keep], s2[keep], p[keep])

    def _resolve_R(self, ns, P, O):
        """Fold the logged reward statements into R(a, s) on the successor lists."""
        A, S, K = ns.shape
        Ob = self.Ob
        qa, qs, _ = np.indices((A, S, K))
        qa, qs, qt = qa.ravel(), qs.ravel(), ns.ravel()
        V = np.zeros((qa.size, Ob))
        for a, s, s2, o, values in self.Rlog:
            m = np.ones(qa.size, bool)
            if a is not None:
                m &= qa == a
            if s is not None:
                m &= qs == s
            if s2 is not None:
                m &= qt == s2
            if not m.any():
                continue
            if isinstance(o, str) and o == "matrix":
                V[m] = values[qt[m]]
            elif isinstance(o, str):
                V[m] = values
            elif o is None:
                V[m] = values
            else:
                V[m, o] = values
        Onext = O[qa, qt]                                   # [Nq, O]
        r_succ = fold_expectation(V, Onext).reshape(A, S, K)
        return fold_expectation(r_succ, P)


def read_pomdp(path_or_file: Any, renormalize: bool = False, *, sparse: bool | None = None,
               dense_limit: int = DENSE_LIMIT, detect_terminal: bool = True
               ) -> TabularPOMDP | SparseTabularPOMDP:
    """Read a Cassandra ``.pomdp`` file (see the module doc for the grammar).

    Args:
      path_or_file: a path or an open text/binary file.
      renormalize: rescale T, O and start rows that do not sum to 1 (beyond 1e-6)
        instead of rejecting them.
      sparse: force the sparse (True) or dense (False) model; default by size
        (``A * S * S > dense_limit`` gives the sparse one).
      dense_limit: the size threshold, default :data:`DENSE_LIMIT` (2**24).
      detect_terminal: mark absorbing zero-reward states terminal when the file
        has no ``# pomdpjax-terminal:`` line.

    Returns:
      A :class:`TabularPOMDP` (``R[a, s, s']`` with the observation folded in) or a
      :class:`SparseTabularPOMDP` (``R[a, s]``).

    Raises:
      PomdpParseError: a malformed file; the message names the file, the line and
        what was expected, or the (action, state) row whose probabilities do not
        sum to 1.
    """
    name = path_name(path_or_file)
    text = read_text(path_or_file)
    return _Parser(text, name, renormalize, sparse, dense_limit, detect_terminal).parse()


# ----- writer ----------------------------------------------------------------------------
def _f(x: float) -> str:
    """Shortest text that reads back as exactly this float64 (and so this float32)."""
    x = float(x)
    if x == 0.0:
        return "0"
    if x == int(x) and abs(x) < 1e15:
        return str(int(x))
    return repr(x)


def _names_line(kind: str, names: Sequence[str] | None, n: int) -> str:
    ok = names is not None and all(
        re.fullmatch(r"[A-Za-z][^\s:#*]*", str(x)) and not _is_number(str(x)) and str(x) not in _KEYWORDS | {"uniform", "identity", "reset", "include", "exclude"}
        for x in names) and len(set(map(str, names))) == n
    return f"{kind}: " + (" ".join(map(str, names)) if ok else str(n))


def write_pomdp(model: TabularPOMDP | SparseTabularPOMDP, path_or_file: Any) -> None:
    """Write a tabular model (dense or sparse) in Cassandra's ``.pomdp`` format.

    Numbers are written with ``repr`` of their float64 value, so a float32 model
    reads back with identical arrays. Names are written when the model has valid
    ones (no spaces, colons or keywords), else counts. Rewards go out as
    ``R: a : s : s' : * v`` (observation-independent), zeros omitted; terminal
    states as a ``# pomdpjax-terminal:`` comment. Transition rows with few non-zero
    entries are written entry by entry, dense rows as a row.
    """
    if isinstance(model, SparseTabularPOMDP):
        sparse = True
        A, S = model.num_actions, model.num_states
        a_i, s_i, _ = np.indices(model.next_states.shape)
        ns, P = sparse_from_triples(A, S, a_i.ravel(), s_i.ravel(), np.asarray(model.next_states).ravel(),
                                    np.asarray(model.next_probs, np.float32).astype(np.float64).ravel())
    elif isinstance(model, TabularPOMDP) or hasattr(model, "T"):
        sparse = False
        T = np.asarray(model.T, np.float32).astype(np.float64)
        A, S = T.shape[:2]
    else:
        raise TypeError(f"write_pomdp needs a TabularPOMDP or SparseTabularPOMDP, got {type(model).__name__}")
    O = np.asarray(model.O, np.float32).astype(np.float64)
    Ob = O.shape[2]
    R = np.asarray(model.R, np.float32).astype(np.float64)
    b0 = np.asarray(model.b0, np.float32).astype(np.float64)
    sn = model.state_names
    snames_ok = _names_line("states", sn, S).split(": ", 1)[1] != str(S)
    an_ok = _names_line("actions", model.action_names, A).split(": ", 1)[1] != str(A)
    on_ok = _names_line("observations", model.obs_names, Ob).split(": ", 1)[1] != str(Ob)
    st = (lambda i: str(sn[i])) if snames_ok else str
    ac = (lambda i: str(model.action_names[i])) if an_ok else str
    ob = (lambda i: str(model.obs_names[i])) if on_ok else str

    out: list[str] = ["# written by pomdpjax.models.io.write_pomdp",
                      f"discount: {_f(model.discount)}", "values: reward",
                      _names_line("states", sn, S), _names_line("actions", model.action_names, A),
                      _names_line("observations", model.obs_names, Ob)]
    term = np.flatnonzero(np.asarray(model.terminal))
    out.append(f"# {_TERMINAL_TAG} " + " ".join(st(int(i)) for i in term))
    out.append("start: " + " ".join(_f(x) for x in b0))
    out.append("")
    # T
    if sparse:
        a_i, s_i, k_i = np.nonzero(P > 0)
        out.extend(f"T: {ac(a)} : {st(s)} : {st(t)} {_f(p)}" for a, s, t, p in
                   zip(a_i.tolist(), s_i.tolist(), ns[a_i, s_i, k_i].tolist(), P[a_i, s_i, k_i].tolist()))
    else:
        for a in range(A):
            if np.array_equal(T[a], np.eye(S)):
                out.append(f"T: {ac(a)}\nidentity")
                continue
            nnz = (T[a] > 0).sum(-1)
            dense_rows = np.flatnonzero(nnz * 4 > S)
            out.extend(f"T: {ac(a)} : {st(s)}\n" + " ".join(_f(x) for x in T[a, s]) for s in dense_rows.tolist())
            s_i, t_i = np.nonzero((T[a] > 0) & (nnz * 4 <= S)[:, None])
            out.extend(f"T: {ac(a)} : {st(s)} : {st(t)} {_f(T[a, s, t])}"
                       for s, t in zip(s_i.tolist(), t_i.tolist()))
    out.append("")
    # O
    for a in range(A):
        nnz = (O[a] > 0).sum(-1)
        dense_rows = np.flatnonzero(nnz * 4 > Ob)
        out.extend(f"O: {ac(a)} : {st(s)}\n" + " ".join(_f(x) for x in O[a, s]) for s in dense_rows.tolist())
        s_i, o_i = np.nonzero((O[a] > 0) & (nnz * 4 <= Ob)[:, None])
        out.extend(f"O: {ac(a)} : {st(s)} : {ob(o)} {_f(O[a, s, o])}" for s, o in zip(s_i.tolist(), o_i.tolist()))
    out.append("")
    # R
    if R.ndim == 2:                        # sparse model: R[a, s]
        a_i, s_i = np.nonzero(R != 0)
        out.extend(f"R: {ac(a)} : {st(s)} : * : * {_f(R[a, s])}" for a, s in zip(a_i.tolist(), s_i.tolist()))
    else:
        for a in range(A):
            if np.all(R[a] == R[a, 0, 0]):
                if R[a, 0, 0] != 0:
                    out.append(f"R: {ac(a)} : * : * : * {_f(R[a, 0, 0])}")
                continue
            const = np.all(R[a] == R[a, :, :1], axis=-1)
            out.extend(f"R: {ac(a)} : {st(s)} : * : * {_f(R[a, s, 0])}"
                       for s in np.flatnonzero(const & (R[a, :, 0] != 0)).tolist())
            s_i, t_i = np.nonzero((R[a] != 0) & ~const[:, None])
            out.extend(f"R: {ac(a)} : {st(s)} : {st(t)} : * {_f(R[a, s, t])}"
                       for s, t in zip(s_i.tolist(), t_i.tolist()))
    text = "\n".join(out) + "\n"
    if isinstance(path_or_file, (str, os.PathLike)):
        with open(path_or_file, "w") as f:
            f.write(text)
    else:
        path_or_file.write(text)
