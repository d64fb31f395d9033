"""What a run reports: the summary of its episodes, the warnings it raises, its
progress bar and its plot.

:func:`run_summary` builds the summary dict of :func:`pomdpjax.simulate.evaluate`
and :func:`pomdpjax.batch.run_batch` alike and :func:`warn_flagged` warns about
what it flags (full search trees, depleted particle beliefs, out-of-range
actions); the command line prints the same dict as its table or JSON.
"""
from __future__ import annotations

import math
import os
import sys
import time
import warnings
from pathlib import Path

import numpy as np

__all__ = ["summarize", "run_summary", "warn_flagged", "ProgressBar", "plot_returns"]


def summarize(discounted: np.ndarray, returns: np.ndarray, steps: np.ndarray) -> dict:
    """Mean, standard error (ddof=1) and a normal-approximation 95% interval."""
    n = int(discounted.shape[0])
    mean = float(np.mean(discounted))
    se = float(np.std(discounted, ddof=1) / math.sqrt(n)) if n > 1 else float("nan")
    return {
        "episodes": n,
        "mean_discounted_return": mean,
        "stderr": se,
        "ci95_low": mean - 1.96 * se,
        "ci95_high": mean + 1.96 * se,
        "mean_return": float(np.mean(returns)),
        "mean_steps": float(np.mean(steps)),
        "total_steps": int(np.sum(steps)),
    }


def run_summary(discounted: np.ndarray, returns: np.ndarray, steps: np.ndarray,
                info_sums: dict, invalid_actions: np.ndarray, *, compile_s: float, run_s: float,
                steps_done: float, sims_done: float, **extra) -> dict:
    """The summary of a run: :func:`summarize`'s keys, then

    * ``compile_s``, ``run_s``: compile (or cache load) and run wall time;
    * ``env_steps_per_s`` (``steps_done / run_s``: the steps computed in this
      call, not those loaded from files) and ``plan_s_per_step`` (its inverse:
      amortised wall time per environment step, planning included, every device
      working in parallel);
    * ``mean_<k>`` for each info entry ``k`` (its sum over the episodes divided
      by the steps taken), ``total_sims`` and ``sims_per_s`` where the info has
      ``num_sims``;
    * the flags (see :func:`warn_flagged`): ``tree_full_steps`` where the info
      has ``tree_full``, ``belief_depleted_steps`` where it has
      ``belief_depleted``, and ``invalid_action_steps`` always;
    * ``extra`` (devices, chunk size, ...), as given.

    Args:
      discounted, returns: float[N]; steps: int[N]; invalid_actions: int[N];
      info_sums: name -> float[N], each entry summed over an episode's steps.
    """
    summary = summarize(discounted, returns, steps)
    summary.update(
        compile_s=float(compile_s), run_s=float(run_s),
        env_steps_per_s=steps_done / run_s if run_s > 0 else float("nan"),
        plan_s_per_step=run_s / steps_done if steps_done > 0 else float("nan"))
    total_steps = max(summary["total_steps"], 1)
    sums = {k: float(np.asarray(v, np.float64).sum()) for k, v in info_sums.items()}
    for k, v in sums.items():
        summary[f"mean_{k}"] = v / total_steps
    if "num_sims" in sums:
        summary["total_sims"] = sums["num_sims"]
        summary["sims_per_s"] = sims_done / run_s if run_s > 0 else float("nan")
    if "tree_full" in sums:
        summary["tree_full_steps"] = int(np.rint(sums["tree_full"]))
    if "belief_depleted" in sums:
        summary["belief_depleted_steps"] = int(np.rint(sums["belief_depleted"]))
    summary["invalid_action_steps"] = int(np.asarray(invalid_actions, np.int64).sum())
    summary.update(extra)
    return summary


def warn_flagged(summary: dict, stacklevel: int = 3) -> None:
    """``warnings.warn`` (a ``RuntimeWarning``) for each flag of ``summary`` above zero.

    * ``tree_full_steps``: the search tree was full, so some simulations' new
      nodes were not stored (raise the tree capacity or ``max_obs``, or lower
      the simulations);
    * ``belief_depleted_steps``: no particle matched the observation, so the
      belief fell back to unconditioned proposals (more particles, or a
      reinvigoration function);
    * ``invalid_action_steps``: the planner's action was outside
      ``[0, num_actions)`` and was clipped into it.
    """
    total = summary.get("total_steps", 0)
    if summary.get("tree_full_steps", 0) > 0:
        warnings.warn(f"the search tree was full on {summary['tree_full_steps']} of {total} "
                      f"steps; some simulations' new nodes were not stored (raise the tree "
                      f"capacity or max_obs, or lower the simulations)", RuntimeWarning,
                      stacklevel=stacklevel)
    if summary.get("belief_depleted_steps", 0) > 0:
        warnings.warn(f"the particle belief was depleted on {summary['belief_depleted_steps']} "
                      f"of {total} steps (no particle matched the observation; the belief fell "
                      f"back to unconditioned proposals): use more particles or a "
                      f"reinvigoration function", RuntimeWarning, stacklevel=stacklevel)
    if summary.get("invalid_action_steps", 0) > 0:
        warnings.warn(f"the planner chose an action outside [0, num_actions) on "
                      f"{summary['invalid_action_steps']} of {total} steps; it was clipped into "
                      f"the range", RuntimeWarning, stacklevel=stacklevel)


class ProgressBar:
    """A one-line progress bar on ``stream`` (stderr): episodes done, episodes per
    second over this run's computed chunks, and the time left.

    On a terminal the line is redrawn in place; elsewhere (logs, pipes) a line is
    printed at each tenth of the run.
    """

    def __init__(self, total: int, stream=None, enabled: bool = True, label: str = ""):
        self.total = int(total)
        self.stream = stream if stream is not None else sys.stderr
        self.enabled = enabled
        self.label = label
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self._t0: float | None = None
        self._base = 0
        self._last_decile = -1

    def start(self, done: int = 0) -> None:
        self._t0 = time.perf_counter()
        self._base = int(done)
        self.update(done)

    def update(self, done: int) -> None:
        if not self.enabled:
            return
        if self._t0 is None:
            self.start(done)
            return
        dt = time.perf_counter() - self._t0
        new = done - self._base
        rate = new / dt if dt > 0 and new > 0 else float("nan")
        left = (self.total - done) / rate if rate == rate and rate > 0 else float("nan")
        frac = done / self.total if self.total else 1.0
        width = 24
        fill = int(round(frac * width))
        bar = "#" * fill + "-" * (width - fill)
        eta = _fmt_time(left) if left == left else "?"
        rs = f"{rate:,.1f}" if rate == rate else "?"
        line = (f"{self.label}[{bar}] {done}/{self.total} episodes  {rs} ep/s  "
                f"{_fmt_time(dt)} elapsed  {eta} left")
        if self.tty:
            self.stream.write("\r" + line + ("\n" if done >= self.total else ""))
            self.stream.flush()
        else:
            decile = int(frac * 10)
            if decile != self._last_decile or done >= self.total:
                self._last_decile = decile
                self.stream.write(line + "\n")
                self.stream.flush()


def _fmt_time(s: float) -> str:
    s = max(0.0, float(s))
    m, sec = divmod(int(round(s)), 60)
    h, m = divmod(m, 60)
    return f"{h}:{m:02d}:{sec:02d}" if h else f"{m}:{sec:02d}"


def plot_returns(path: str | os.PathLike, discounted_returns: np.ndarray, title: str = "") -> Path:
    """Save a figure: the distribution of discounted returns (histogram) and the
    running mean with its 95% interval (normal approximation, s.e. with ddof=1).

    Raises:
      ImportError: matplotlib is missing (``pip install 'pomdpjax[plot]'``).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    x = np.asarray(discounted_returns, np.float64)
    k = np.arange(1, x.size + 1)
    mean = np.cumsum(x) / k
    sq = np.cumsum(x * x)
    var = np.where(k > 1, (sq - k * mean * mean) / np.maximum(k - 1, 1), np.nan)
    se = np.sqrt(np.maximum(var, 0.0) / k)
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(10, 3.8))
    a1.hist(x, bins=min(50, max(5, int(np.sqrt(x.size)))), color="tab:blue", alpha=0.8)
    a1.axvline(mean[-1], color="k", lw=1, label=f"mean {mean[-1]:.3f}")
    a1.set_xlabel("discounted return")
    a1.set_ylabel("episodes")
    a1.legend()
    a2.plot(k, mean, color="tab:blue", lw=1, label="running mean")
    a2.fill_between(k, mean - 1.96 * se, mean + 1.96 * se, color="tab:blue", alpha=0.25,
                    label="95% interval")
    a2.set_xlabel("episodes")
    a2.set_ylabel("mean discounted return")
    a2.legend()
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(p, dpi=110)
    plt.close(fig)
    return p
