"""Pictures of 3D object search: beliefs as z-slices, the camera's view, episodes.

* :func:`draw_belief_slices`: one row per target, one column per z level; each
  panel is that target's voxel marginal (found bit summed out) on the ``x``-``y``
  plane at height ``z``, with the obstacles, the robot (on its own level) and the
  true targets (on theirs) marked.
* :func:`draw_view`: the voxels in view of the robot's camera
  (:meth:`~pomdpjax.envs.search3d.Search3DPOMDP.view_mask`), as a row of z-slices
  (``kind="slices"``) or a 3D voxel plot (``kind="voxels"``).
* :func:`draw_episode`: a few frames of a replayed episode in one figure, one row
  per frame, each the maximum over the targets' marginals (or the belief of one
  target) with the robot, its view and the true targets.
* :func:`replay` runs one episode as :func:`pomdpjax.run_episode` does and keeps
  every state and belief (also for the MJX environment, whose states then carry the
  physics ``qpos``); :func:`render_mjx_frames` draws such states offscreen with
  ``mujoco.Renderer`` and :func:`draw_images` lays images out in a figure.

In the slices ``x`` runs to the right and ``y`` up (``origin="lower"``); a slice
``z`` is the plane of voxels ``(x, y, z)``. The heat map's colour scale is
probability 0 to 1 through a square root (``PowerNorm(0.5)``), the same in every
panel. Artists carry gids for tests and restyling: ``belief`` (heat map),
``view`` (in-view voxels, RGBA), ``obstacles`` (RGBA), ``robot`` (scatter, marker
the camera direction: a triangle for +-x / +-y, ``^`` / ``v`` for +-z),
``targets`` and ``found_targets`` (scatter).

Inputs may be jax or numpy arrays. matplotlib (and, for :func:`render_mjx_frames`,
mujoco) is imported inside the functions: importing this module loads neither.
Figures are ``matplotlib.figure.Figure`` objects, not registered with pyplot,
never shown or saved here (in a notebook, ``display(fig)``). Offscreen rendering
needs an OpenGL backend chosen by the process before mujoco is imported
(``MUJOCO_GL=egl`` or ``osmesa``); this module never sets it.
"""
from __future__ import annotations

from typing import Any, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from pomdpjax.envs._replay import Replay, frame, frame_title, replay_from, rgba
from pomdpjax.envs.search3d import camera
from pomdpjax.envs.search3d.model import ACTIONS, Search3DPOMDP, Search3DRobot, agent

__all__ = ["draw_belief_slices", "draw_view", "draw_episode", "draw_images", "marginals", "view_cube",
           "replay", "Replay", "render_mjx_frames"]

# Marker of the robot per camera direction (+x, -x, +y, -y, +z, -z).
_ROBOT_MARKERS = (">", "<", "^", "v", "P", "X")
_VIEW_RGBA = (1.0, 0.75, 0.0, 0.45)
_OBSTACLE_RGBA = (0.15, 0.15, 0.15, 1.0)


def marginals(belief: Any, num_voxels: int) -> np.ndarray:
    """float64[k, C]: each target's voxel marginal (found bit summed out) of an
    ``ObjectHistograms`` or of its ``probs`` float[k, 2C]."""
    probs = np.asarray(getattr(belief, "probs", belief), np.float64)
    if probs.ndim != 2 or probs.shape[1] != 2 * num_voxels:
        raise ValueError(f"belief: expected probs of shape [k, {2 * num_voxels}] (2 * voxels), "
                         f"got {probs.shape}")
    return probs[:, :num_voxels] + probs[:, num_voxels:]


def _check_model(model: Any) -> Search3DPOMDP:
    if not isinstance(model, Search3DPOMDP):
        raise TypeError(f"model: expected a Search3DPOMDP, got {type(model).__name__}")
    return model


def _state_arrays(model: Search3DPOMDP, state: Any) -> tuple[np.ndarray, int, np.ndarray, np.ndarray]:
    """(pos int[3], direction, target xyz int[k, 3], found bool[k]) on the host, checked."""
    try:
        pos = np.asarray(state.robot.pos).astype(int)
        direction = np.asarray(state.robot.direction).astype(int)
        voxels = np.asarray(state.objects.voxel).astype(int).reshape(-1)
        found = np.asarray(state.objects.found).astype(bool).reshape(-1)
    except AttributeError:
        raise TypeError("state: expected an ObjectState of 3D search (robot.pos, robot.direction, "
                        f"objects.voxel, objects.found), got {type(state).__name__}") from None
    if pos.shape != (3,) or direction.shape != ():
        raise ValueError(f"state: robot.pos must have shape (3,) and direction () (one state, "
                         f"not a batch), got {pos.shape} and {direction.shape}")
    if voxels.shape != (model.n_targets,) or found.shape != voxels.shape:
        raise ValueError(f"state: expected {model.n_targets} targets, got voxels {voxels.shape}, "
                         f"found {found.shape}")
    n = model.n
    xyz = np.stack([voxels % n, voxels // n % n, voxels // (n * n)], axis=-1)
    return pos, int(direction), xyz, found


@jax.jit
def _view_mask(model: Search3DPOMDP, pos: jax.Array, direction: jax.Array) -> jax.Array:
    return model.view_mask(Search3DRobot(pos, direction))


def view_cube(model: Search3DPOMDP, pos: Any, direction: Any) -> np.ndarray:
    """bool[z, y, x] (each of size ``n``): the voxels in view of a camera at ``pos``
    int[3] looking along ``direction`` (0..5)."""
    m = _check_model(model)
    mask = _view_mask(m, jnp.asarray(pos, jnp.int32), jnp.asarray(direction, jnp.int32))
    return np.asarray(mask).reshape(m.n, m.n, m.n)


def _obstacle_cube(model: Search3DPOMDP) -> np.ndarray:
    return np.asarray(model.obstacle_mask, bool).reshape(model.n, model.n, model.n)


def _zs(model: Search3DPOMDP, zs: Sequence[int] | None) -> list[int]:
    chosen = list(range(model.n)) if zs is None else [int(z) for z in zs]
    bad = [z for z in chosen if not 0 <= z < model.n]
    if not chosen or bad:
        raise ValueError(f"zs: expected levels in [0, {model.n}), got {list(zs or [])}")
    return chosen


def _draw_slice(ax: Any, model: Search3DPOMDP, z: int, heat: np.ndarray | None,
                view: np.ndarray | None, pos: np.ndarray, direction: int, xyz: np.ndarray,
                found: np.ndarray, cmap: str) -> None:
    """Draw level ``z`` on ``ax``: heat float[y, x] or None, view bool[y, x] or None,
    the obstacles, the robot when on this level, the targets on this level."""
    from matplotlib.colors import PowerNorm

    n = model.n
    extent = (-0.5, n - 0.5, -0.5, n - 0.5)
    kw = {"extent": extent, "origin": "lower", "interpolation": "nearest"}
    if heat is not None:
        ax.imshow(heat, cmap=cmap, norm=PowerNorm(0.5, vmin=0.0, vmax=1.0), gid="belief", **kw)
    if view is not None:
        ax.imshow(rgba(view, _VIEW_RGBA), gid="view", **kw)
    ax.imshow(rgba(_obstacle_cube(model)[z], _OBSTACLE_RGBA), gid="obstacles", **kw)
    here = xyz[:, 2] == z
    for gid, sel, colour, edge in (("targets", here & ~found, "tab:red", "white"),
                                   ("found_targets", here & found, "limegreen", "black")):
        ax.scatter(xyz[sel, 0], xyz[sel, 1], marker="*", s=150, c=colour, edgecolors=edge,
                   gid=gid, zorder=3)
    for i in np.flatnonzero(here):
        ax.annotate(str(i), (xyz[i, 0], xyz[i, 1]), xytext=(4, 4), textcoords="offset points",
                    fontsize=7, zorder=4)
    if pos[2] == z:
        ax.scatter([pos[0]], [pos[1]], marker=_ROBOT_MARKERS[direction], s=110, c="tab:purple",
                   edgecolors="white", gid="robot", zorder=5)
    ax.set_xlim(extent[0], extent[1])
    ax.set_ylim(extent[2], extent[3])
    ax.set_xticks(np.arange(-0.5, n, 1.0), minor=True)
    ax.set_yticks(np.arange(-0.5, n, 1.0), minor=True)
    ax.grid(which="minor", color="0.8", linewidth=0.5)
    ax.tick_params(which="both", length=0, labelsize=6)
    ax.set_aspect("equal")


def _new_figure(rows: int, cols: int, panel_size: float, projection: str | None = None):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(panel_size * cols, panel_size * rows), layout="constrained")
    FigureCanvasAgg(fig)
    kw = {} if projection is None else {"subplot_kw": {"projection": projection}}
    return fig, fig.subplots(rows, cols, squeeze=False, **kw)


def draw_belief_slices(model: Search3DPOMDP, state: Any, belief: Any, *,
                       zs: Sequence[int] | None = None, show_view: bool = True,
                       title: str | None = None, cmap: str = "Blues",
                       panel_size: float = 2.2) -> Any:
    """A row of z-slices of each target's marginal; returns the ``Figure``.

    Args:
      model: a :class:`Search3DPOMDP` (one world).  state: an ``ObjectState``
        (robot ``pos`` int[3], ``direction``; objects ``voxel``, ``found`` [k]).
      belief: an ``ObjectHistograms`` or its ``probs`` float[k, 2C].
      zs: the levels drawn (default all ``n``).  show_view: overlay the voxels in
        the camera's view.  title: the figure's ``suptitle``.  cmap, panel_size.

    The figure has ``k * len(zs)`` Axes, row ``i`` target ``i``; panel titles give
    ``z`` and the target's ``P(found)`` and the slice's probability mass.

    Raises:
      TypeError / ValueError: naming the argument (a batch of states, a belief of
        another shape, a level outside the grid).
    """
    m = _check_model(model)
    pos, direction, xyz, found = _state_arrays(m, state)
    marg = marginals(belief, m.num_voxels)
    if marg.shape[0] != m.n_targets:
        raise ValueError(f"belief: expected {m.n_targets} targets, got {marg.shape[0]}")
    pfound = np.asarray(getattr(belief, "probs", belief), np.float64)[:, m.num_voxels:].sum(1)
    levels = _zs(m, zs)
    view = view_cube(m, pos, direction) if show_view else None
    fig, axes = _new_figure(m.n_targets, len(levels), float(panel_size))
    for i in range(m.n_targets):
        cube = marg[i].reshape(m.n, m.n, m.n)
        for j, z in enumerate(levels):
            _draw_slice(axes[i, j], m, z, cube[z], None if view is None else view[z], pos,
                        direction, xyz, found, cmap)
            axes[i, j].set_title(f"target {i}, z = {z}: mass {cube[z].sum():.2f}"
                                 + (f"\nP(found) {pfound[i]:.2f}" if j == 0 else ""), fontsize=7)
    if title is not None:
        fig.suptitle(title, fontsize=9)
    return fig


def _draw_voxels(ax: Any, model: Search3DPOMDP, view: np.ndarray, pos: np.ndarray,
                 xyz: np.ndarray, found: np.ndarray) -> None:
    """The 3D picture: obstacles and in-view voxels as cubes, robot and targets as points
    at voxel centres (voxel ``(x, y, z)`` spans ``[x, x + 1]`` etc.)."""
    n = model.n
    for gid, cube, colour in (("obstacles", _obstacle_cube(model), (0.3, 0.3, 0.3, 0.9)),
                              ("view", view, _VIEW_RGBA)):
        if cube.any():
            for coll in ax.voxels(cube.transpose(2, 1, 0), facecolors=colour,
                                  edgecolor=(0, 0, 0, 0.15)).values():
                coll.set_gid(gid)
    ax.scatter([pos[0] + 0.5], [pos[1] + 0.5], [pos[2] + 0.5], marker="o", s=60,
               c="tab:purple", gid="robot", depthshade=False)
    for gid, sel, colour in (("targets", ~found, "tab:red"), ("found_targets", found, "limegreen")):
        ax.scatter(xyz[sel, 0] + 0.5, xyz[sel, 1] + 0.5, xyz[sel, 2] + 0.5, marker="*", s=120,
                   c=colour, edgecolors="black", gid=gid, depthshade=False)
    for lim in (ax.set_xlim, ax.set_ylim, ax.set_zlim):
        lim(0, n)
    ax.set_xlabel("x", fontsize=7)
    ax.set_ylabel("y", fontsize=7)
    ax.set_zlabel("z", fontsize=7)
    ax.tick_params(labelsize=6)


def draw_view(model: Search3DPOMDP, state: Any, *, kind: str = "slices",
              zs: Sequence[int] | None = None, title: str | None = None,
              panel_size: float = 2.2) -> Any:
    """The voxels in view of ``state``'s robot camera; returns the ``Figure``.

    Args:
      model: a :class:`Search3DPOMDP`.  state: an ``ObjectState`` (the robot's
        ``pos`` and ``direction``; its targets are marked).
      kind: ``"slices"`` (one Axes per level in ``zs``, default all, titled with
        the number of voxels in view there) or ``"voxels"`` (one 3D Axes).
      title: the figure's ``suptitle`` (default: the pose and the voxel count).
    """
    if kind not in ("slices", "voxels"):
        raise ValueError(f"kind must be 'slices' or 'voxels', got {kind!r}")
    m = _check_model(model)
    pos, direction, xyz, found = _state_arrays(m, state)
    view = view_cube(m, pos, direction)
    if kind == "voxels":
        fig, axes = _new_figure(1, 1, 2.0 * float(panel_size), projection="3d")
        _draw_voxels(axes[0, 0], m, view, pos, xyz, found)
    else:
        levels = _zs(m, zs)
        fig, axes = _new_figure(1, len(levels), float(panel_size))
        for j, z in enumerate(levels):
            _draw_slice(axes[0, j], m, z, None, view[z], pos, direction, xyz, found, "Blues")
            axes[0, j].set_title(f"z = {z}: {int(view[z].sum())} in view", fontsize=7)
    default = (f"robot at {tuple(int(v) for v in pos)} looking "
               f"{ACTIONS[6 + direction][4:]}: {int(view.sum())} voxels in view")
    fig.suptitle(default if title is None else title, fontsize=9)
    return fig


def _steps(states: Any, steps: Sequence[int] | None) -> list[int]:
    shape = np.shape(states.robot.pos)
    if len(shape) != 2:
        raise ValueError(f"states: expected stacked states (robot.pos of shape [T, 3]), got {shape}")
    chosen = list(range(shape[0])) if steps is None else [int(t) for t in steps]
    bad = [t for t in chosen if not 0 <= t < shape[0]]
    if not chosen or bad:
        raise ValueError(f"steps: {bad or chosen} outside [0, {shape[0]}) (the stacked states)")
    return chosen


def draw_episode(model: Search3DPOMDP, states: Any, beliefs: Any = None,
                 steps: Sequence[int] | None = None, actions: Any = None, rewards: Any = None,
                 *, target: int | None = None, zs: Sequence[int] | None = None,
                 cmap: str = "Blues", panel_size: float = 2.0) -> Any:
    """Frames of an episode in one ``Figure``: one row per step in ``steps``
    (default all), one column per level in ``zs`` (default all).

    ``states`` (and ``beliefs``) are stacked along a leading axis as :func:`replay`
    returns them (frame ``t``: after ``t`` steps); each panel shows the robot's
    view, the heat map the maximum over the targets' marginals (``target=i``: that
    target's), and the row's first title step ``t - 1``'s action and reward
    (``actions`` / ``rewards`` [T], optional). The figure has
    ``len(steps) * len(zs)`` Axes.
    """
    m = _check_model(model)
    chosen, levels = _steps(states, steps), _zs(m, zs)
    fig, axes = _new_figure(len(chosen), len(levels), float(panel_size))
    for r, t in enumerate(chosen):
        pos, direction, xyz, found = _state_arrays(m, frame(states, t))
        heat = None
        if beliefs is not None:
            marg = marginals(frame(beliefs, t), m.num_voxels)
            heat = (marg.max(0) if target is None else marg[int(target)]).reshape(m.n, m.n, m.n)
        view = view_cube(m, pos, direction)
        for j, z in enumerate(levels):
            _draw_slice(axes[r, j], m, z, None if heat is None else heat[z], view[z], pos,
                        direction, xyz, found, cmap)
            head = frame_title(t, actions, rewards, ACTIONS) + "\n" if j == 0 else ""
            axes[r, j].set_title(f"{head}z = {z}", fontsize=7)
    return fig


def replay(model: Any, key: jax.Array, start_state: Any, belief0: Any, planner: Any,
           max_steps: int, agent_model: Search3DPOMDP | None = None) -> Replay:
    """Run one episode from ``start_state`` and keep every state and belief.

    The control loop, keys and freezing after termination are those of
    :func:`pomdpjax.run_episode` (one ``lax.scan``; see
    :func:`pomdpjax.envs._replay.replay_from`), so from the environment's start the
    actions equal ``run_episode``'s. Pure JAX: the same key gives the same replay.

    Args:
      model: the environment: a :class:`Search3DPOMDP` (``environment(...)``) or an
        MJX environment (anything with an ``abstract`` Search3DPOMDP, e.g.
        ``search3d_mjx.MjxSearch3D``).
      key: PRNG key.  start_state: the true start (``model.init_state(key)``).
      belief0: the agent's initial belief (or a function ``key -> belief``).
      planner: a :class:`~pomdpjax.policies.Planner`.  max_steps: positive int ``T``.
      agent_model: the agent's model (default ``agent(model)``, or
        ``agent(model.abstract)``: a uniform prior).

    Returns:
      A :class:`Replay` (states and beliefs with leading axis ``T + 1``).
    """
    abstract = model if isinstance(model, Search3DPOMDP) else getattr(model, "abstract", None)
    if not isinstance(abstract, Search3DPOMDP):
        raise TypeError("model: expected a Search3DPOMDP or an MJX environment with an "
                        f"'abstract' Search3DPOMDP, got {type(model).__name__}")
    agent_model = agent(abstract) if agent_model is None else agent_model
    return replay_from(model, agent_model, key, start_state, belief0, planner, max_steps)


def _overview_camera(mujoco: Any, room: float, azimuth: float, elevation: float) -> Any:
    """A free camera inside the room looking at its lower centre."""
    cam = mujoco.MjvCamera()
    cam.type = mujoco.mjtCamera.mjCAMERA_FREE
    cam.lookat[:] = (0.5 * room, 0.5 * room, 0.3 * room)
    cam.distance, cam.azimuth, cam.elevation = 0.62 * room, float(azimuth), float(elevation)
    return cam


def render_mjx_frames(env: Any, states: Any, steps: Sequence[int] | None = None, *,
                      view: str = "overview", width: int = 320, height: int = 240,
                      azimuth: float = 225.0, elevation: float = -35.0,
                      fovy: float = 80.0) -> np.ndarray:
    """uint8[len(steps), height, width, 3]: offscreen pictures of MJX states.

    Args:
      env: an MJX environment (``search3d_mjx.MjxSearch3D``: ``scene.mj`` the
        ``mujoco.MjModel``, ``scene.voxel`` metres, ``abstract.n``).
      states: stacked states as :func:`replay` returns them (``robot.qpos``
        [T, nq], ``objects.voxel`` [T, k]).  steps: the frames (default all).
      view: ``"overview"`` (a free camera inside the room, at ``azimuth`` /
        ``elevation`` degrees, field of view ``fovy``) or ``"eye"`` (the robot's
        camera).

    Each frame is ``mujoco.mj_forward`` of the state's ``qpos`` with the targets
    (mocap bodies) at their voxels' centres, drawn on a copy of ``env.scene.mj``
    with a brighter headlight. Needs a working OpenGL backend: set
    ``MUJOCO_GL`` (``egl``, ``osmesa``) in the process before mujoco is first
    imported; without one mujoco raises (the caller decides to skip).
    """
    import copy

    import mujoco

    if view not in ("overview", "eye"):
        raise ValueError(f"view must be 'overview' or 'eye', got {view!r}")
    mj = copy.deepcopy(env.scene.mj)
    mj.vis.global_.fovy = float(fovy)
    mj.vis.headlight.ambient[:] = 0.45          # a copy: the caller's model keeps its light
    mj.vis.headlight.diffuse[:] = 0.6
    n, vox = int(env.abstract.n), float(env.scene.voxel)
    qpos, voxels = np.asarray(states.robot.qpos), np.asarray(states.objects.voxel)
    chosen = _steps(states, steps)
    d = mujoco.MjData(mj)
    cam = _overview_camera(mujoco, n * vox, azimuth, elevation) if view == "overview" else "eye"
    out = np.zeros((len(chosen), int(height), int(width), 3), np.uint8)
    with mujoco.Renderer(mj, int(height), int(width)) as renderer:
        for i, t in enumerate(chosen):
            d.qpos[:] = qpos[t]
            v = voxels[t]
            d.mocap_pos[:] = (np.stack([v % n, v // n % n, v // (n * n)], -1) + 0.5) * vox
            mujoco.mj_forward(mj, d)
            renderer.update_scene(d, camera=cam)
            out[i] = renderer.render()
    return out


def draw_images(images: Any, titles: Sequence[str] | None = None, *, max_cols: int = 4,
                panel_size: float = 2.6) -> Any:
    """A ``Figure`` of images uint8[N, H, W, 3] (e.g. :func:`render_mjx_frames`'s),
    ``max_cols`` per row, titled with ``titles`` (N strings)."""
    imgs = np.asarray(images)
    if imgs.ndim != 4 or imgs.shape[-1] not in (3, 4) or len(imgs) == 0:
        raise ValueError(f"images: expected shape [N, H, W, 3], got {imgs.shape}")
    if titles is not None and len(titles) != len(imgs):
        raise ValueError(f"titles: expected {len(imgs)} strings, got {len(titles)}")
    cols = max(1, min(len(imgs), int(max_cols)))
    rows = -(-len(imgs) // cols)
    aspect = imgs.shape[1] / imgs.shape[2]
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(panel_size * cols, panel_size * aspect * rows + 0.3), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(rows, cols, squeeze=False).ravel()
    for i, ax in enumerate(axes):
        ax.set_axis_off()
        if i < len(imgs):
            ax.imshow(imgs[i], gid="frame")
            if titles is not None:
                ax.set_title(titles[i], fontsize=7)
    return fig
