"""Pure MJX functions of the 3D search scene: drive the joints, read the camera,
test what the camera sees.

Every function takes an ``mjx.Model`` (from ``mjx.put_model``) and an
``mjx.Data``; none is jitted here (wrap them in ``jax.jit`` / ``jax.vmap``).
Camera frame (MuJoCo's): ``cam_xmat`` columns are the camera's right, up and
backward axes; it looks along minus the third column.
"""
from __future__ import annotations

from typing import Any

import chex
import jax
import jax.numpy as jnp

from pomdpjax.envs.search3d_mjx.scene import ROBOT_GROUP

__all__ = ["execute", "camera_pose", "visible", "in_frustum", "refresh", "RAY_GROUPS",
           "FOV_DEG", "NEAR"]

#: Horizontal (and, aspect 1, vertical) field of view of the camera, degrees.
FOV_DEG = 45.0
#: Near plane, metres.
NEAR = 0.1
#: Geom groups a visibility ray can hit: every group but the robot's own.
RAY_GROUPS = tuple(0 if g == ROBOT_GROUP else 1 for g in range(6))


def _mjx():
    """``mujoco.mjx``, imported with its import-time messages ("Failed to import
    warp" on a CPU) sent to stderr, so that a command's stdout (``eval --json``)
    stays parseable."""
    import contextlib
    import sys

    with contextlib.redirect_stdout(sys.stderr):
        from mujoco import mjx
    return mjx


def refresh(mjx_model: Any, data: Any) -> Any:
    """``data`` with positions (bodies, geoms, cameras) recomputed from its qpos and
    mocap_pos (``mjx.kinematics`` then ``mjx.camlight``)."""
    mjx = _mjx()
    return mjx.camlight(mjx_model, mjx.kinematics(mjx_model, data))


def execute(mjx_model: Any, data: Any, targets: jax.Array, substeps: int) -> Any:
    """Drive the position actuators to ``targets`` for ``substeps`` physics steps.

    Args:
      mjx_model: the scene's ``mjx.Model``.
      data: ``mjx.Data`` at the start.
      targets: float32[nu] joint targets (the actuators' ``ctrl``; clipped to their
        control ranges by MuJoCo).
      substeps: static positive int, the number of ``mjx.step`` calls (a
        ``lax.scan``).

    Returns:
      ``mjx.Data`` after the steps, its positions refreshed (:func:`refresh`) so that
      ``cam_xpos`` / ``geom_xpos`` match its ``qpos``.
    """
    if isinstance(substeps, bool) or int(substeps) < 1:
        raise ValueError(f"execute: substeps must be a positive int, got {substeps!r}")
    mjx = _mjx()
    targets = jnp.asarray(targets, data.ctrl.dtype)
    chex.assert_shape(targets, data.ctrl.shape)
    d = data.replace(ctrl=targets)

    def body(d, _):
        return mjx.step(mjx_model, d), None

    d, _ = jax.lax.scan(body, d, None, length=int(substeps))
    return refresh(mjx_model, d)


def camera_pose(mjx_model: Any, data: Any, camera: int = 0) -> tuple[jax.Array, jax.Array]:
    """``(position float32[3], rotation float32[3, 3])`` of camera ``camera`` (static
    int id) from ``data.cam_xpos`` / ``data.cam_xmat`` (world frame; the rotation's
    columns are the camera's right, up and backward axes)."""
    del mjx_model
    return data.cam_xpos[camera], data.cam_xmat[camera].reshape(3, 3)


def in_frustum(position: jax.Array, rotation: jax.Array, points: jax.Array, far: float,
               fov_deg: float = FOV_DEG, near: float = NEAR) -> jax.Array:
    """bool[m]: ``points`` float[m, 3] lie in the camera's frustum (depth in
    ``[near, far]`` along the view axis, and within ``fov_deg / 2`` of it in the
    camera's horizontal and vertical planes: aspect 1)."""
    rel = points - position[None, :]
    right, up, back = rotation[:, 0], rotation[:, 1], rotation[:, 2]
    depth = -rel @ back
    t = jnp.tan(jnp.radians(jnp.asarray(fov_deg, jnp.float32)) / 2.0)
    side, high = rel @ right, rel @ up
    return ((depth >= near) & (depth <= far) & (jnp.abs(side) <= t * depth)
            & (jnp.abs(high) <= t * depth))


def visible(mjx_model: Any, data: Any, points: jax.Array, far: float,
            geom_ids: jax.Array | None = None, camera: int = 0, fov_deg: float = FOV_DEG,
            near: float = NEAR) -> jax.Array:
    """bool[m]: each point is seen by the camera.

    A point is seen when it is in the frustum (:func:`in_frustum`) and the ray cast
    with ``mjx.ray`` from the camera towards it (robot geoms skipped) hits nothing
    before it: the first hit is the point's own geom (``geom_ids``), or lies at or
    beyond the point, or there is none.

    Args:
      mjx_model, data: the scene (``data``'s positions up to date, see :func:`refresh`).
      points: float[m, 3] world positions, metres.
      far: far plane, metres (> 0, static or traced).
      geom_ids: optional int32[m], each point's own geom id (``-1``: none).
      camera: static camera id.  fov_deg, near: see :func:`in_frustum`.
    """
    mjx = _mjx()
    points = jnp.asarray(points, jnp.float32)
    if points.ndim != 2 or points.shape[-1] != 3:
        raise ValueError(f"visible: points must have shape [m, 3], got {points.shape}")
    m = points.shape[0]
    own = (jnp.full((m,), -1, jnp.int32) if geom_ids is None
           else jnp.asarray(geom_ids, jnp.int32))
    chex.assert_shape(own, (m,))
    pos, rot = camera_pose(mjx_model, data, camera)
    rel = points - pos[None, :]
    dist = jnp.linalg.norm(rel, axis=-1)
    unit = rel / jnp.maximum(dist, 1e-9)[:, None]
    hit_d, hit_g = jax.vmap(lambda v: mjx.ray(mjx_model, data, pos, v, RAY_GROUPS))(unit)
    clear = (hit_g < 0) | (hit_g == own) | (hit_d >= dist - 1e-4)
    return in_frustum(pos, rot, points, far, fov_deg, near) & clear
