"""Shared pieces of the file readers: the parse error, row checks, model assembly."""
from __future__ import annotations

import os
from typing import Any, Sequence

import numpy as np

from pomdpjax.models.sparse import SparseTabularPOMDP, sparse_tabular_pomdp
from pomdpjax.models.tabular import TabularPOMDP, tabular_pomdp

__all__ = ["PomdpParseError", "DENSE_LIMIT", "use_sparse", "check_rows", "absorbing_zero_reward",
           "fold_expectation"]

#: A model is read as a dense :class:`TabularPOMDP` when its dense ``T[A, S, S']``
#: has at most this many entries (2**24: 64 MB in float32, and as much again for
#: the dense ``R[A, S, S']``); larger models are read as a
#: :class:`SparseTabularPOMDP`. Every ``.pomdp`` file of the classic benchmarks
#: (TagAvoid: 5 x 870 x 870 = 3.8 M) is dense; RockSample(7, 8) is sparse.
DENSE_LIMIT = 2**24


class PomdpParseError(ValueError):
    """A malformed model or policy file.

    The message names the file, the line (when known) and what was expected.
    Attributes ``path`` and ``line`` (``None`` when unknown) hold them too.
    """

    def __init__(self, path: Any, line: int | None, message: str):
        self.path = str(path)
        self.line = line
        where = f"{self.path}:{line}" if line is not None else self.path
        super().__init__(f"{where}: {message}")


def use_sparse(num_actions: int, num_states: int, sparse: bool | None,
               dense_limit: int = DENSE_LIMIT) -> bool:
    """Whether to build the sparse model: ``sparse`` when given, else by size."""
    if sparse is not None:
        return bool(sparse)
    return num_actions * num_states * num_states > dense_limit


def _label(i: int, names: Sequence[str] | None) -> str:
    return f"{names[i]} ({i})" if names is not None else str(i)


def check_rows(path: Any, table: str, probs: np.ndarray, axis_labels: Sequence[str],
               axis_names: Sequence[Sequence[str] | None], renormalize: bool,
               atol: float = 1e-6) -> np.ndarray:
    """Validate (and optionally renormalise) distributions over the last axis.

    ``probs`` is float64[..., N]; ``axis_labels`` / ``axis_names`` label the leading
    axes (e.g. ``("action", "state")`` and their value names). Raises
    :class:`PomdpParseError` naming the file, the table and the offending row.
    Returns the (renormalised) array.
    """
    def row(idx):
        return ", ".join(f"{lab}={_label(int(i), nm)}" for lab, i, nm in zip(axis_labels, idx, axis_names))

    if not np.all(np.isfinite(probs)):
        idx = np.argwhere(~np.isfinite(probs))[0]
        raise PomdpParseError(path, None, f"{table} row ({row(idx[:-1])}) holds {probs[tuple(idx)]}: "
                                          "expected finite probabilities")
    if np.any(probs < 0):
        idx = np.argwhere(probs < 0)[0]
        raise PomdpParseError(path, None, f"{table} row ({row(idx[:-1])}) holds a negative entry "
                                          f"{probs[tuple(idx)]:.6g} at index {int(idx[-1])}: expected "
                                          "probabilities in [0, 1]")
    sums = probs.sum(-1)
    if renormalize:
        if np.any(sums <= 0):
            idx = np.argwhere(np.atleast_1d(sums <= 0))[0] if sums.ndim else ()
            raise PomdpParseError(path, None, f"{table} row ({row(idx)}) is all zeros: cannot renormalise")
        return probs / sums[..., None]
    # 1e-12 of slack: a row written with 6 decimals such as 3 x 0.166667 + 0.5 misses
    # 1 by exactly 1e-6 in decimal, a hair more in binary floating point.
    bad = np.abs(sums - 1.0) > atol + 1e-12
    if np.any(bad):
        idx = np.argwhere(np.atleast_1d(bad))[0] if sums.ndim else ()
        s = float(sums[tuple(idx)]) if sums.ndim else float(sums)
        what = f"{table} row ({row(idx)})" if sums.ndim else table
        raise PomdpParseError(path, None, f"{what} sums to {s:.9g}: expected 1 (within {atol:g}); "
                                          "pass renormalize=True to rescale rows")
    return probs


def fold_expectation(values: np.ndarray, probs: np.ndarray) -> np.ndarray:
    """``sum_i probs[..., i] values[..., i] / sum_i probs[..., i]`` (0 where the row is empty).

    Dividing by the row sum makes the expectation of a constant exactly that
    constant, so files written from float32 models read back identically.
    """
    num = np.sum(probs * values, axis=-1)
    den = np.sum(probs, axis=-1)
    return np.where(den > 0, num / np.where(den > 0, den, 1.0), 0.0)


def absorbing_zero_reward(next_states: np.ndarray, next_probs: np.ndarray, R: np.ndarray) -> np.ndarray:
    """bool[S]: states that every action keeps in place with probability one and
    reward zero. They are marked terminal: the value of such a state is 0 whatever
    follows, so the model's values are unchanged and episodes end there."""
    S = next_states.shape[1]
    stay = np.where(next_states == np.arange(S)[None, :, None], next_probs, 0.0).sum(-1)  # [A, S]
    return np.all(np.abs(stay - 1.0) <= 1e-9, axis=0) & np.all(R == 0.0, axis=0)


def build_model(path: Any, *, sparse: bool, T: np.ndarray | None, coo: tuple | None,
                O: np.ndarray, R: np.ndarray, b0: np.ndarray, discount: float,
                terminal: np.ndarray | None, state_names, action_names, obs_names,
                detect_terminal: bool = True) -> TabularPOMDP | SparseTabularPOMDP:
    """Assemble the model from validated float64 arrays.

    Dense: ``T`` [A, S, S] and ``R`` [A, S, S]. Sparse: ``coo = (next_states,
    next_probs)`` [A, S, K] and ``R`` [A, S]. ``terminal`` None: detected with
    :func:`absorbing_zero_reward` when ``detect_terminal``.

    Raises:
      PomdpParseError: naming ``path`` when the model's own checks fail (a
        non-finite reward, a discount outside (0, 1]).
    """
    try:
        return _build_model(sparse, T, coo, O, R, b0, discount, terminal, detect_terminal,
                            dict(state_names=state_names, action_names=action_names,
                                 obs_names=obs_names))
    except PomdpParseError:
        raise
    except ValueError as e:   # the model constructors' checks (finite rewards, discount, ...)
        raise PomdpParseError(path, None, str(e)) from None


def _build_model(sparse, T, coo, O, R, b0, discount, terminal, detect_terminal, names):
    if sparse:
        ns, P = coo
        if terminal is None:
            terminal = absorbing_zero_reward(ns, P, R) if detect_terminal else None
        return sparse_tabular_pomdp(ns, P, O, R, b0, discount, terminal, atol=1e-5, **names)
    if terminal is None and detect_terminal:
        A, S, _ = T.shape
        diag = T[:, np.arange(S), np.arange(S)]
        Rexp = fold_expectation(R, T)
        terminal = np.all(np.abs(diag - 1.0) <= 1e-9, axis=0) & np.all(Rexp == 0.0, axis=0)
    return tabular_pomdp(T, O, R, b0, discount, terminal, atol=1e-5, **names)


def path_name(path_or_file: Any) -> str:
    """A printable name for a path or an open file."""
    if isinstance(path_or_file, (str, os.PathLike)):
        return os.fspath(path_or_file)
    return getattr(path_or_file, "name", "<stream>")


def read_text(path_or_file: Any) -> str:
    """The whole text of a path or an open (text or binary) file."""
    if isinstance(path_or_file, (str, os.PathLike)):
        with open(path_or_file, "rb") as f:
            data = f.read()
    else:
        data = path_or_file.read()
    if isinstance(data, bytes):
        data = data.decode("utf-8", errors="replace")
    return data


class XmlNode:
    """A minimal XML element with its line number (xml.etree keeps none).

    Attributes: ``tag``, ``attrib`` (dict), ``text`` (character data directly
    inside, concatenated), ``children`` (list), ``line`` (1-based).
    """

    __slots__ = ("tag", "attrib", "text", "children", "line")

    def __init__(self, tag: str, attrib: dict, line: int):
        self.tag, self.attrib, self.text, self.children, self.line = tag, attrib, "", [], line

    def __iter__(self):
        return iter(self.children)

    def get(self, key: str, default: Any = None) -> Any:
        return self.attrib.get(key, default)


def parse_xml(data: str | bytes, path: Any) -> XmlNode:
    """Parse XML into :class:`XmlNode` elements that know their line numbers.

    Raises :class:`PomdpParseError` with the line of the first syntax error.
    """
    import xml.parsers.expat as expat

    parser = expat.ParserCreate()
    stack: list[XmlNode] = []
    root: list[XmlNode] = []

    def start(tag, attrib):
        node = XmlNode(tag.rsplit(":", 1)[-1], attrib, parser.CurrentLineNumber)
        if stack:
            stack[-1].children.append(node)
        else:
            root.append(node)
        stack.append(node)

    def end(tag):
        stack.pop()

    def chars(text):
        if stack:
            stack[-1].text += text

    parser.StartElementHandler = start
    parser.EndElementHandler = end
    parser.CharacterDataHandler = chars
    if isinstance(data, str):
        data = data.encode("utf-8")
        # the text is already decoded: drop a declared encoding so expat reads UTF-8
        head, sep, rest = data.partition(b"?>")
        if sep and head.lstrip().startswith(b"<?xml"):
            import re as _re
            data = _re.sub(rb"encoding\s*=\s*(['\"])[^'\"]*\1", b"", head) + sep + rest
    try:
        parser.Parse(data, True)
    except expat.ExpatError as e:
        raise PomdpParseError(path, e.lineno, f"not well-formed XML: {expat.errors.messages[e.code]}") from None
    except LookupError as e:   # the XML declaration names an encoding Python does not know
        raise PomdpParseError(path, 1, f"unknown encoding in the XML declaration: {e}") from None
    if not root:
        raise PomdpParseError(path, None, "no XML element found")
    return root[0]


def read_raw(path_or_file: Any) -> str | bytes:
    """The content of a path (bytes) or an open file (as it reads)."""
    if isinstance(path_or_file, (str, os.PathLike)):
        with open(path_or_file, "rb") as f:
            return f.read()
    return path_or_file.read()
