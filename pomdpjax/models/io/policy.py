"""SARSOP ``.policy`` files: alpha vectors with their actions.

The format (APPL's ``policyx.xsd``)::

    <Policy version="0.1" type="value" model="..." ...>
      <AlphaVector vectorLength="S" numObsValue="1" numVectors="N">
        <Vector action="a" obsValue="0">v_0 v_1 ... v_{S-1}</Vector>
        <SparseVector action="a" obsValue="0"><Entry>i v_i</Entry> ...</SparseVector>
        ...
      </AlphaVector>
    </Policy>

For a model with fully observable state variables (a MOMDP), SARSOP writes one set
of vectors per value of those variables (``obsValue``) over the hidden part of
the state only; :func:`read_policy` returns ``obsValue`` on request and leaves
the mapping to flattened states to the caller.
"""
from __future__ import annotations

import os
from typing import Any
from xml.sax.saxutils import quoteattr

import numpy as np

from pomdpjax.models.io.common import PomdpParseError, parse_xml, path_name, read_raw

__all__ = ["read_policy", "write_policy"]


def _int_attr(path, el, name: str, lo: int = 0) -> int:
    raw = el.get(name)
    if raw is None:
        raise PomdpParseError(path, el.line, f"<{el.tag}> needs a {name} attribute (an integer >= {lo})")
    try:
        v = int(raw.strip())
    except ValueError:
        raise PomdpParseError(path, el.line, f"<{el.tag}> {name}={raw!r}: expected an integer >= {lo}") from None
    if v < lo:
        raise PomdpParseError(path, el.line, f"<{el.tag}> {name}={v}: expected an integer >= {lo}")
    return v


def read_policy(path_or_file: Any, return_obs_values: bool = False):
    """Read a SARSOP ``.policy`` file.

    Returns:
      ``(alphas float32[N, L], actions int32[N])`` with ``L = vectorLength`` (the
      number of states for a flat POMDP), or ``(alphas, actions, obs_values
      int32[N])`` with ``return_obs_values=True``. The value of a belief ``b`` is
      ``max_i alphas[i] @ b`` and the policy takes ``actions[argmax]``.

    Raises:
      PomdpParseError: naming the file, the line and what was expected (missing
        attributes, a vector of the wrong length, a count that does not match).
    """
    path = path_name(path_or_file)
    root = parse_xml(read_raw(path_or_file), path)
    if root.tag != "Policy":
        raise PomdpParseError(path, root.line, f"expected a <Policy> root element, found <{root.tag}>")
    blocks = [c for c in root if c.tag == "AlphaVector"]
    if len(blocks) != 1:
        raise PomdpParseError(path, root.line, f"expected one <AlphaVector> element, found {len(blocks)}")
    av = blocks[0]
    L = _int_attr(path, av, "vectorLength", 1)
    n_obs = _int_attr(path, av, "numObsValue", 1) if av.get("numObsValue") is not None else 1
    vecs = [c for c in av if c.tag in ("Vector", "SparseVector")]
    if av.get("numVectors") is not None:
        n = _int_attr(path, av, "numVectors", 0)
        if n != len(vecs):
            raise PomdpParseError(path, av.line, f"numVectors={n} but the file holds {len(vecs)} vectors")
    alphas = np.zeros((len(vecs), L), np.float64)
    actions = np.zeros(len(vecs), np.int32)
    obs_values = np.zeros(len(vecs), np.int32)
    for i, el in enumerate(vecs):
        actions[i] = _int_attr(path, el, "action", 0)
        obs_values[i] = _int_attr(path, el, "obsValue", 0) if el.get("obsValue") is not None else 0
        if obs_values[i] >= n_obs:
            raise PomdpParseError(path, el.line, f"obsValue={obs_values[i]}: expected [0, {n_obs})")
        try:
            if el.tag == "Vector":
                vals = np.array([float(w) for w in el.text.split()], np.float64)
                if vals.size != L:
                    raise PomdpParseError(path, el.line, f"<Vector> holds {vals.size} numbers: expected "
                                                         f"vectorLength={L}")
                alphas[i] = vals
            else:
                for entry in el:
                    if entry.tag != "Entry":
                        continue
                    words = entry.text.split()
                    if len(words) != 2:
                        raise PomdpParseError(path, entry.line, "<Entry> expects '<index> <value>'")
                    j = int(words[0])
                    if not 0 <= j < L:
                        raise PomdpParseError(path, entry.line, f"<Entry> index {j}: expected [0, {L})")
                    alphas[i, j] = float(words[1])
        except ValueError as e:
            if isinstance(e, PomdpParseError):
                raise
            raise PomdpParseError(path, el.line, f"<{el.tag}>: expected numbers ({e})") from None
    if not np.all(np.isfinite(alphas)):
        i = int(np.argwhere(~np.isfinite(alphas))[0][0])
        raise PomdpParseError(path, vecs[i].line, "vector holds a non-finite value: expected finite numbers")
    out = (alphas.astype(np.float32), actions)
    return out + (obs_values,) if return_obs_values else out


def write_policy(path_or_file: Any, alphas: Any, actions: Any, obs_values: Any = None,
                 model: str = "", num_obs_values: int | None = None) -> None:
    """Write alpha vectors in SARSOP's ``.policy`` format (dense ``<Vector>`` rows).

    Args:
      path_or_file: a path or an open text file.
      alphas: float[N, L] alpha vectors.
      actions: int[N] their actions.
      obs_values: optional int[N] (default 0: a flat POMDP).
      model: the model file name recorded in the header.
      num_obs_values: default ``max(obs_values) + 1``.

    Numbers are written with ``repr`` of their float64 value, so float32 vectors
    read back identically.
    """
    alphas = np.asarray(alphas, np.float64)
    actions = np.asarray(actions)
    if alphas.ndim != 2:
        raise ValueError(f"alphas must have shape [N, L], got {alphas.shape}")
    N, L = alphas.shape
    if actions.shape != (N,) or not np.issubdtype(actions.dtype, np.integer):
        raise ValueError(f"actions must be integers of shape [N={N}], got {actions.dtype} {actions.shape}")
    if np.any(actions < 0):
        raise ValueError(f"actions[{int(np.argmax(actions < 0))}] is negative: expected an action index")
    if not np.all(np.isfinite(alphas)):
        i = tuple(int(k) for k in np.argwhere(~np.isfinite(alphas))[0])
        raise ValueError(f"alphas[{i[0]}, {i[1]}] is {alphas[i]}: expected finite values")
    ov = np.zeros(N, np.int64) if obs_values is None else np.asarray(obs_values)
    if ov.shape != (N,):
        raise ValueError(f"obs_values must have shape [N={N}], got {ov.shape}")
    n_obs = int(ov.max()) + 1 if num_obs_values is None and N else (num_obs_values or 1)
    lines = ['<?xml version="1.0" encoding="ISO-8859-1"?>',
             f'<Policy version="0.1" type="value" model={quoteattr(str(model))} '
             'xmlns:xsi="http://www.w3.org/2001/XMLSchema-instance" '
             'xsi:noNamespaceSchemaLocation="policyx.xsd">',
             f'<AlphaVector vectorLength="{L}" numObsValue="{n_obs}" numVectors="{N}">']
    alphas32 = alphas.astype(np.float32).astype(np.float64)
    for i in range(N):
        vals = " ".join(repr(float(x)) for x in alphas32[i])
        lines.append(f'<Vector action="{int(actions[i])}" obsValue="{int(ov[i])}">{vals} </Vector>')
    lines += ["</AlphaVector>", "</Policy>", ""]
    text = "\n".join(lines)
    if isinstance(path_or_file, (str, os.PathLike)):
        with open(path_or_file, "w", encoding="latin-1") as f:
            f.write(text)
    else:
        path_or_file.write(text)
