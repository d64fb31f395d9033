"""Pictures of multi-object search: a world, its belief, an episode.

:func:`draw_world` draws one state (grid, obstacles, the robot and its heading,
the sensor's field of view, the true targets) and, given a belief, each object's
cell marginal as a heat map. :func:`draw_episode` draws a list of frames and
:func:`animate_episode` returns a ``FuncAnimation`` of them (not saved, not
shown). An :class:`~pomdpjax.Episode` keeps observations, not states; to draw one,
:func:`replay` runs the episode again and stacks its states and beliefs.

Layouts (``layout=``):

* ``"panels"`` (default with a belief): one panel per object, its marginal
  ``probs[i, :C] + probs[i, C:]`` as the heat map, titled with its ``P(found)``
  and peak;
* ``"overlay"``: one panel, the heat map the cell-wise maximum of the objects'
  marginals (what any target's belief highlights).

The heat map's colour scale is the same in every panel and frame: probability
0 to 1 through a square root (``PowerNorm(0.5)``), so that a uniform prior over
100 cells is visibly tinted and a sure cell is dark. Without a belief there is
one panel and no heat map. Each artist carries a gid,
for tests and for restyling: ``belief`` (heat map image), ``fov`` (field of
view, an RGBA image), ``obstacles`` (RGBA image), ``robot`` (circle),
``heading`` (arrow), ``targets`` and ``found_targets`` (scatter collections).

Inputs may be jax or numpy arrays. matplotlib is imported inside the functions
(``import pomdpjax`` does not load it); figures are
``matplotlib.figure.Figure`` objects, not registered with pyplot, so drawing
needs no display (in a notebook, ``display(fig)`` or leave it last in a cell).
"""
from __future__ import annotations

import functools
import math
from typing import Any, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from pomdpjax.envs._replay import Replay, frame, frame_title, replay_from, rgba
from pomdpjax.envs.mos.model import ACTIONS, MosPOMDP, agent
from pomdpjax.models.objects import ObjectState

__all__ = ["draw_world", "draw_episode", "animate_episode", "marginals", "replay", "Replay"]

_LAYOUTS = ("panels", "overlay")


def marginals(belief: Any, num_cells: int) -> np.ndarray:
    """float64[n, C], each object's cell marginal (found bit summed out) of an
    :class:`~pomdpjax.beliefs.objects.ObjectHistograms` or of its ``probs``
    float[n, 2C]."""
    probs = np.asarray(getattr(belief, "probs", belief), np.float64)
    if probs.ndim != 2 or probs.shape[1] != 2 * num_cells:
        raise ValueError(f"belief: expected probs of shape [n, {2 * num_cells}] (2 * cells), "
                         f"got {probs.shape}")
    return probs[:, :num_cells] + probs[:, num_cells:]


def _found_probs(belief: Any, num_cells: int) -> np.ndarray:
    probs = np.asarray(getattr(belief, "probs", belief), np.float64)
    return probs[:, num_cells:].sum(axis=1)


def _state_arrays(model: MosPOMDP, state: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(pose int[3], cells int[n], found bool[n]) on the host, checked."""
    try:
        pose = np.asarray(state.robot.pose).astype(int)
        cells = np.asarray(state.objects.cell).astype(int).reshape(-1)
        found = np.asarray(state.objects.found).astype(bool).reshape(-1)
    except AttributeError:
        raise TypeError(f"state: expected an ObjectState of a MosPOMDP (robot.pose, "
                        f"objects.cell, objects.found), got {type(state).__name__}") from None
    if pose.shape != (3,):
        raise ValueError(f"state: robot.pose must have shape (3,) (one state, not a batch), "
                         f"got {pose.shape}")
    if cells.shape != (model.n_targets,) or found.shape != cells.shape:
        raise ValueError(f"state: expected {model.n_targets} targets, got cells {cells.shape}, "
                         f"found {found.shape}")
    return pose, cells, found


@functools.partial(jax.jit, static_argnums=2)
def _view_mask(model: MosPOMDP, pose: jax.Array, region: str) -> jax.Array:
    return model.view_mask(pose, region)


def _draw_panel(ax: Any, model: MosPOMDP, pose: np.ndarray, cells: np.ndarray,
                found: np.ndarray, heat: np.ndarray | None, region: str, cmap: str) -> None:
    """Draw one state (and a heat map over cells, float[C]) on ``ax``."""
    from matplotlib.colors import PowerNorm
    from matplotlib.patches import Circle

    w, l = model.width, model.length
    extent = (-0.5, w - 0.5, l - 0.5, -0.5)
    if heat is not None:
        ax.imshow(heat.reshape(l, w), cmap=cmap, norm=PowerNorm(0.5, vmin=0.0, vmax=1.0),
                  extent=extent, interpolation="nearest", gid="belief")
    fov = np.asarray(_view_mask(model, jnp.asarray(pose, jnp.int32), region)).reshape(l, w)
    ax.imshow(rgba(fov, (1.0, 0.75, 0.0, 0.4)), extent=extent, interpolation="nearest",
              gid="fov")
    obst = np.asarray(model.obstacle_mask, bool).reshape(l, w)
    ax.imshow(rgba(obst, (0.15, 0.15, 0.15, 1.0)), extent=extent, interpolation="nearest",
              gid="obstacles")
    x, y, d = (int(v) for v in pose)
    ax.add_patch(Circle((x, y), 0.28, facecolor="tab:purple", edgecolor="white", gid="robot"))
    ang = d * math.pi / 2
    ax.arrow(x, y, 0.48 * math.cos(ang), 0.48 * math.sin(ang), width=0.07, head_width=0.24,
             head_length=0.16, facecolor="black", edgecolor="white", linewidth=0.6,
             length_includes_head=True, gid="heading")
    tx, ty = cells % w, cells // w
    ax.scatter(tx[~found], ty[~found], marker="*", s=160, c="tab:red", edgecolors="white",
               gid="targets", zorder=3)
    ax.scatter(tx[found], ty[found], marker="*", s=160, c="limegreen", edgecolors="black",
               gid="found_targets", zorder=3)
    for i, (cx, cy) in enumerate(zip(tx, ty)):
        ax.annotate(str(i), (cx, cy), xytext=(5, 5), textcoords="offset points", fontsize=7,
                    color="black", zorder=4,
                    bbox={"boxstyle": "round,pad=0.1", "fc": "white", "alpha": 0.7, "lw": 0})
    ax.set_xlim(extent[0], extent[1])
    ax.set_ylim(extent[2], extent[3])
    ax.set_xticks(np.arange(-0.5, w, 1.0), minor=True)
    ax.set_yticks(np.arange(-0.5, l, 1.0), minor=True)
    ax.grid(which="minor", color="0.8", linewidth=0.5)
    ax.tick_params(which="both", length=0, labelsize=6)
    ax.set_aspect("equal")


def _panels(model: MosPOMDP, belief: Any, layout: str) -> list[tuple[np.ndarray | None, str]]:
    """(heat map float[C] or None, title) per panel."""
    if layout not in _LAYOUTS:
        raise ValueError(f"layout must be one of {_LAYOUTS}, got {layout!r}")
    if belief is None:
        return [(None, "")]
    marg = marginals(belief, model.num_cells)
    if marg.shape[0] != model.n_targets:
        raise ValueError(f"belief: expected {model.n_targets} objects, got {marg.shape[0]}")
    if layout == "overlay":
        return [(marg.max(axis=0), "belief: max over targets")]
    pf = _found_probs(belief, model.num_cells)
    return [(marg[i], f"target {i}: P(found) {pf[i]:.2f}, peak {marg[i].max():.2f}")
            for i in range(marg.shape[0])]


def _new_axes(n: int, max_cols: int, panel_size: float) -> tuple[Any, list[Any]]:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    cols = max(1, min(n, max_cols))
    rows = -(-n // cols)
    fig = Figure(figsize=(panel_size * cols, panel_size * rows), layout="constrained")
    FigureCanvasAgg(fig)
    grid = fig.subplots(rows, cols, squeeze=False).ravel()
    for extra in grid[n:]:
        fig.delaxes(extra)
    return fig, list(grid[:n])


def draw_world(model: MosPOMDP, state: Any, belief: Any = None, ax: Any = None, *,
               layout: str = "panels", region: str = "in_range", title: str | None = None,
               cmap: str = "Blues", max_cols: int = 4, panel_size: float = 3.0) -> Any:
    """Draw ``state`` (and ``belief``) of ``model``; returns the ``Figure``.

    Args:
      model: a :class:`MosPOMDP` (one world, not a stacked batch).
      state: an :class:`ObjectState` (robot ``pose`` int[3]; objects ``cell`` and
        ``found`` of shape [n]), jax or numpy arrays.
      belief: ``None``, an ``ObjectHistograms`` or its ``probs`` float[n, 2C].
      ax: ``None`` (a new figure), one Axes (drawn there as ``"overlay"``), or a
        sequence of as many Axes as panels.
      layout: ``"panels"`` or ``"overlay"`` (see the module docstring).
      region: the field of view drawn: ``"in_range"`` (what LOOK observes) or
        ``"on_beam"`` (what FIND marks).
      title: the figure's title (``suptitle``); max_cols: panels per row;
        cmap: the heat map's colour map; panel_size: inches per panel.

    Raises:
      TypeError / ValueError: naming the argument (a batch of states, a belief of
        another shape, an unknown layout, too few axes).
    """
    pose, cells, found = _state_arrays(model, state)
    if ax is not None and not isinstance(ax, (list, tuple, np.ndarray)):
        layout = "overlay"
    panels = _panels(model, belief, layout)
    if ax is None:
        fig, axes = _new_axes(len(panels), int(max_cols), float(panel_size))
    else:
        axes = list(np.ravel(ax)) if isinstance(ax, (list, tuple, np.ndarray)) else [ax]
        if len(axes) != len(panels):
            raise ValueError(f"ax: expected {len(panels)} Axes (one per panel), got {len(axes)}")
        fig = axes[0].figure
    for a, (heat, sub) in zip(axes, panels):
        _draw_panel(a, model, pose, cells, found, heat, region, cmap)
        a.set_title(sub, fontsize=8)
    if title is not None:
        fig.suptitle(title, fontsize=9)
    return fig


def _steps(states: Any, steps: Sequence[int] | None) -> list[int]:
    n = int(np.shape(states.robot.pose)[0]) if np.ndim(states.robot.pose) == 2 else 0
    if n == 0:
        raise ValueError("states: expected stacked states (robot.pose of shape [T, 3]), got "
                         f"shape {np.shape(states.robot.pose)}")
    chosen = list(range(n)) if steps is None else [int(t) for t in steps]
    bad = [t for t in chosen if not 0 <= t < n]
    if bad:
        raise ValueError(f"steps: {bad} outside [0, {n}) (the number of stacked states)")
    return chosen


def draw_episode(model: MosPOMDP, states: Any, beliefs: Any = None,
                 steps: Sequence[int] | None = None, actions: Any = None,
                 rewards: Any = None, **kwargs: Any) -> list[Any]:
    """One :func:`draw_world` ``Figure`` per step in ``steps`` (default all).

    ``states`` (and ``beliefs``) are stacked along a leading axis, as
    :func:`replay` returns them (frame ``t`` is the state after ``t`` steps);
    ``actions`` / ``rewards`` [T] (optional) title frame ``t`` with step ``t - 1``'s.
    ``kwargs`` go to :func:`draw_world` (not ``ax`` or ``title``).
    """
    return [draw_world(model, frame(states, t), frame(beliefs, t),
                       title=frame_title(t, actions, rewards, ACTIONS), **kwargs)
            for t in _steps(states, steps)]


def animate_episode(model: MosPOMDP, states: Any, beliefs: Any = None,
                    steps: Sequence[int] | None = None, actions: Any = None,
                    rewards: Any = None, interval: int = 400, **kwargs: Any) -> Any:
    """A ``matplotlib.animation.FuncAnimation`` over the frames of
    :func:`draw_episode` (one figure, redrawn per frame; ``interval`` in ms).
    Returned, not saved: in a notebook ``HTML(anim.to_jshtml())`` shows it."""
    from matplotlib.animation import FuncAnimation

    chosen = _steps(states, steps)
    layout = kwargs.pop("layout", "panels")
    first = draw_world(model, frame(states, chosen[0]), frame(beliefs, chosen[0]),
                       layout=layout, title=frame_title(chosen[0], actions, rewards, ACTIONS), **kwargs)
    axes = list(first.axes)
    draw_kw = {k: v for k, v in kwargs.items() if k in ("region", "cmap")}

    def update(i):
        t = chosen[i]
        for a in axes:
            a.clear()
        draw_world(model, frame(states, t), frame(beliefs, t), ax=axes if len(axes) > 1
                   else axes[0], layout=layout, title=frame_title(t, actions, rewards, ACTIONS),
                   **draw_kw)
        return axes

    return FuncAnimation(first, update, frames=len(chosen), interval=int(interval), blit=False)


def replay(model: MosPOMDP, key: jax.Array, start_state: ObjectState, belief0: Any,
           planner: Any, max_steps: int, agent_model: MosPOMDP | None = None) -> Replay:
    """Run one episode from ``start_state`` and keep every state and belief.

    The control loop, key layout and freezing after termination are those of
    :func:`pomdpjax.run_episode` (one ``lax.scan``), so with ``start_state`` the
    environment's start the actions equal ``run_episode(key, model,
    agent_model, belief0, planner, max_steps)``'s. Pure JAX: the same key gives
    the same replay.

    Args:
      model: the environment's :class:`MosPOMDP`.
      key: PRNG key.  start_state: the true start (e.g. ``true_state(model)``).
      belief0: the agent's initial belief (or a function ``key -> belief``).
      planner: a :class:`~pomdpjax.policies.Planner`.
      max_steps: a positive int, the number of steps ``T``.
      agent_model: the agent's model (default ``agent(model)``: a uniform prior).

    Returns:
      A :class:`Replay` (states and beliefs with leading axis ``T + 1``).
    """
    if not isinstance(model, MosPOMDP):
        raise TypeError(f"model: expected a MosPOMDP, got {type(model).__name__}")
    agent_model = agent(model) if agent_model is None else agent_model
    return replay_from(model, agent_model, key, start_state, belief0, planner, max_steps)
