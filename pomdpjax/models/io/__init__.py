"""Model and policy files: Cassandra ``.pomdp``, POMDPX and SARSOP ``.policy``.

``load_model(path)`` picks the reader by extension. Readers return a dense
:class:`~pomdpjax.models.tabular.TabularPOMDP` for models whose dense
``T[A, S, S']`` has at most :data:`DENSE_LIMIT` (2**24) entries, else a
:class:`~pomdpjax.models.sparse.SparseTabularPOMDP`. See ``docs/formats.md``.
"""
from __future__ import annotations

import os
from typing import Any

from pomdpjax.models.io.cassandra import read_pomdp, write_pomdp
from pomdpjax.models.io.common import DENSE_LIMIT, PomdpParseError

__all__ = ["load_model", "is_model_path", "read_pomdp", "write_pomdp", "read_pomdpx", "read_policy", "write_policy",
           "PomdpParseError", "DENSE_LIMIT"]


def is_model_path(name: str) -> bool:
    """``name`` designates a model file (``.pomdp`` / ``.pomdpx``, or any path with
    a separator) rather than a registry name."""
    return name.endswith((".pomdp", ".pomdpx")) or os.path.sep in name


def load_model(path: Any, renormalize: bool = False, **kwargs: Any):
    """Read a ``.pomdp`` or ``.pomdpx`` file (by extension) into a tabular model.

    ``kwargs`` go to the reader (``sparse``, ``dense_limit``, ``detect_terminal``).
    Raises :class:`PomdpParseError` (a ``ValueError``) for malformed files and
    ``ValueError`` for an unknown extension.
    """
    p = os.fspath(path)
    if p.endswith(".pomdpx"):
        return read_pomdpx(p, renormalize=renormalize, **kwargs)
    if p.endswith(".pomdp"):
        return read_pomdp(p, renormalize=renormalize, **kwargs)
    raise ValueError(f"load_model: {p}: expected a .pomdp or .pomdpx file")


from pomdpjax.models.io.pomdpx import read_pomdpx  # noqa: E402
from pomdpjax.models.io.policy import read_policy, write_policy  # noqa: E402
