"""Tree inspection, in the spirit of pomdp-py's ``TreeDebugger`` (host side, numpy).

Works on a concrete :class:`pomdpjax.solvers.tree.SearchTree` (e.g.
``info["tree"]`` from a planner's ``plan``); for a batched tree (from ``vmap``)
pick one with :meth:`TreeDebugger.from_batch` or ``index=``.

    dbg = TreeDebugger(info["tree"], action_names=ACTIONS, obs_names=OBSERVATIONS)
    dbg.nodes_per_depth()       # [1, 6, 36, ...]
    dbg.best_sequence()         # [(action, obs_key, Q, visits), ...] along max-Q actions
    dbg.table(0)                # the root's per-action visits / Q / children
    print(dbg.render(depth=2))  # readable top levels
"""
from __future__ import annotations

from typing import Any, Sequence

import jax
import numpy as np

from pomdpjax.solvers.tree import SearchTree

__all__ = ["TreeDebugger"]


class TreeDebugger:
    """Read-only views of a search tree.

    Args:
      tree: a concrete :class:`SearchTree` (no batch axis, or pass ``index``).
      action_names: optional names of the actions (index → str).
      obs_names: optional names of the observation keys (key → str).
      index: pick tree ``index`` of a batch of trees (leading axis).
    """

    def __init__(self, tree: SearchTree, action_names: Sequence[str] | None = None,
                 obs_names: Sequence[str] | dict | None = None, index: int | None = None):
        t = jax.tree_util.tree_map(np.asarray, tree)
        if index is not None:
            t = jax.tree_util.tree_map(lambda x: x[index], t)
        if t.node_visits.ndim != 1:
            raise ValueError(f"expected one tree, got a batch of shape {t.node_visits.shape[:-1]}; "
                             "pass index=i")
        self.t = t
        self.action_names = list(action_names) if action_names is not None else None
        self.obs_names = obs_names

    @classmethod
    def from_batch(cls, tree: SearchTree, index: int, **kwargs) -> "TreeDebugger":
        return cls(tree, index=index, **kwargs)

    # ----- names ------------------------------------------------------------------
    def _a(self, a: int) -> str:
        return self.action_names[a] if self.action_names else f"a{a}"

    def _o(self, o: int) -> str:
        if self.obs_names is None:
            return f"o{o}"
        try:
            return str(self.obs_names[o])
        except (KeyError, IndexError, TypeError):
            return f"o{o}"

    # ----- queries ----------------------------------------------------------------
    @property
    def num_nodes(self) -> int:
        return int(self.t.num_nodes)

    @property
    def num_sims(self) -> int:
        return int(self.t.num_sims)

    def nodes_per_depth(self) -> list[int]:
        """Number of allocated nodes at each depth (index 0 = the root)."""
        d = self.t.node_depth[: self.num_nodes]
        return np.bincount(d).tolist()

    def children(self, node: int, action: int) -> list[tuple[int, int]]:
        """``[(obs_key, child), ...]`` of (node, action); a vector key is a tuple."""
        kids = self.t.children[node, action]
        keys = self.t.obs_keys[node, action]
        return [(_key(k), int(c)) for k, c in zip(keys, kids) if c >= 0]

    def table(self, node: int = 0) -> list[dict]:
        """Per-action rows of ``node``: action, legal, visits, Q, children."""
        rows = []
        for a in range(self.t.q_values.shape[-1]):
            rows.append({"action": a, "name": self._a(a), "legal": bool(self.t.legal[node, a]),
                         "visits": int(self.t.action_visits[node, a]),
                         "q": float(self.t.q_values[node, a]),
                         "children": self.children(node, a)})
        return rows

    def best_action(self, node: int = 0) -> int:
        """Highest-Q legal action with visits at ``node`` (as the planner picks)."""
        q = np.where(self.t.legal[node] & (self.t.action_visits[node] > 0),
                     self.t.q_values[node], -np.inf)
        return int(np.argmax(q))

    def best_sequence(self, max_len: int | None = None) -> list[tuple[int, int, float, int]]:
        """Follow the best action and, under it, the most visited child.

        Returns ``[(action, obs_key, Q, visits), ...]`` from the root until a node
        without children (or ``max_len`` steps).
        """
        out, node = [], 0
        while max_len is None or len(out) < max_len:
            if not (self.t.action_visits[node] > 0).any():
                break
            a = self.best_action(node)
            kids = self.children(node, a)
            q, n = float(self.t.q_values[node, a]), int(self.t.action_visits[node, a])
            if not kids:
                out.append((a, -1, q, n))
                break
            visits = [int(self.t.node_visits[c]) for _, c in kids]
            okey, child = kids[int(np.argmax(visits))]
            out.append((a, okey, q, n))
            node = child
        return out

    def path_to(self, node: int) -> list[tuple[int, int]]:
        """``[(action, obs_key), ...]`` from the root to ``node``."""
        path = []
        while node > 0:
            path.append((int(self.t.parent_action[node]), _key(self.t.parent_obs[node])))
            node = int(self.t.parent[node])
        return path[::-1]

    def render(self, depth: int = 2, node: int = 0, min_visits: int = 1) -> str:
        """A readable tree down to ``depth`` levels below ``node`` (actions with at
        least ``min_visits`` visits)."""
        lines = [f"node {node} (visits {int(self.t.node_visits[node])}, depth "
                 f"{int(self.t.node_depth[node])}); tree: {self.num_nodes} nodes, "
                 f"{self.num_sims} sims, full={bool(self.t.node_overflow + self.t.obs_overflow > 0)}"]

        def walk(v: int, level: int, indent: str):
            if level >= depth:
                return
            for row in self.table(v):
                if row["visits"] < min_visits:
                    continue
                lines.append(f"{indent}{row['name']}: n={row['visits']} Q={row['q']:.3f}")
                for okey, c in row["children"]:
                    lines.append(f"{indent}  {self._o(okey)} -> node {c} "
                                 f"(visits {int(self.t.node_visits[c])})")
                    walk(c, level + 1, indent + "    ")

        walk(node, 0, "  ")
        return "\n".join(lines)

    def __repr__(self) -> str:
        return f"TreeDebugger({self.num_nodes} nodes, {self.num_sims} sims, per depth {self.nodes_per_depth()})"


def _key(k) -> int | tuple[int, ...]:
    """An observation key as an int (scalar keys) or a tuple of ints (vector keys)."""
    k = np.asarray(k)
    return int(k) if k.ndim == 0 else tuple(int(v) for v in k)
