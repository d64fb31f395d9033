"""The frustum camera of 3D object search: field of view and occlusion, pure JAX.

Voxel centres sit on the integer lattice; an offset is ``voxel - camera`` (int32[3]).
The camera sits at the centre of the robot's voxel and looks along one of six axis
directions (:data:`DIRECTIONS`). Its frustum is a square pyramid (aspect 1) with
full angle ``fov``, cut by the near and far planes. A voxel is

* **in the frustum** when ``near < depth < far`` (``depth = offset . DIRECTIONS[d]``)
  and both lateral components satisfy ``|o_j| < depth * tan(fov / 2)`` (the
  inequalities are strict, as mos3d's ``FrustumCamera.within_range``);
* **occluded** when the open segment between the two voxel centres meets the open
  unit cube of an obstacle voxel (a ray that only grazes an obstacle's face, edge
  or corner passes).

The occlusion test is a voxel ray march along the offset's dominant axis: at each
intermediate layer ``s`` (``1 <= s < L``, ``L`` the dominant component's size) the
segment's lateral position lies within half a voxel of ``offset * s / L``, so it
can only meet the 3 x 3 voxels around the nearest lattice point; each of those is
tested exactly, in integer arithmetic (no rounding: the result is the same on
every backend). The march has a static number of layers, so the test is jit- and
vmap-able with no loop over voxels.
"""
from __future__ import annotations

import functools

import chex
import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["DIRECTIONS", "voxel_coords", "voxel_index", "in_frustum", "segment_meets_voxel",
           "occluded", "visible", "march_layers"]

#: Unit vector of each camera direction: 0 +x, 1 -x, 2 +y, 3 -y, 4 +z, 5 -z.
DIRECTIONS = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]],
                      np.int32)

#: The 9 lateral neighbour offsets of a march layer, per dominant axis: int32[3, 9, 3].
_LATERAL9 = np.array([[[0 if ax == a else (i if ax == b else j) for ax in range(3)]
                       for i in (-1, 0, 1) for j in (-1, 0, 1)]
                      for a, (b, c) in enumerate(((1, 2), (0, 2), (0, 1)))], np.int32)


def voxel_coords(v: jax.Array, n: int) -> jax.Array:
    """int32[..., 3] ``(x, y, z)`` of flat indices ``v = (z * n + y) * n + x``."""
    v = jnp.asarray(v, jnp.int32)
    return jnp.stack([v % n, (v // n) % n, v // (n * n)], axis=-1)


def voxel_index(xyz: jax.Array, n: int) -> jax.Array:
    """int32[...] flat index ``(z * n + y) * n + x`` of ``xyz`` int32[..., 3]."""
    xyz = jnp.asarray(xyz, jnp.int32)
    return (xyz[..., 2] * n + xyz[..., 1]) * n + xyz[..., 0]


def march_layers(n: int, far: float, tan_half: float) -> int:
    """Static number of march layers that covers every in-frustum offset of an
    ``n``-grid: the dominant component of such an offset is below
    ``far * max(1, tan_half)`` and at most ``n - 1``."""
    reach = int(np.ceil(float(far) * max(1.0, float(tan_half))))
    return max(1, min(n - 2, reach - 1))


def in_frustum(offset: jax.Array, direction: jax.Array, tan_half: jax.Array,
               near: jax.Array, far: jax.Array) -> jax.Array:
    """bool: the voxel centre at ``offset`` (int32[3]) lies strictly inside the
    frustum of a camera looking along ``direction`` (int32 in 0..5)."""
    axis = jnp.asarray(DIRECTIONS)[jnp.clip(direction, 0, 5)]
    depth = jnp.sum(offset * axis)
    lateral = jnp.abs(offset - depth * axis).astype(jnp.float32)
    lim = depth.astype(jnp.float32) * tan_half
    side = jnp.all((axis != 0) | (lateral < lim))
    d = depth.astype(jnp.float32)
    return (d > near) & (d < far) & side


def segment_meets_voxel(offset: jax.Array, cell: jax.Array) -> jax.Array:
    """bool[...]: the open segment from 0 to ``offset`` (int32[3]) meets the open
    unit cube centred at ``cell`` (int32[..., 3]).

    Per axis the segment ``t * offset`` is inside the cube's slab for ``t`` in an
    open interval ``(lo, hi)`` with ``lo = (2 c - 1) / (2 o)`` (ends swapped for
    ``o < 0``; every ``t`` when ``o = 0`` and ``c = 0``, none when ``o = 0 != c``).
    The segment meets the cube when ``max(0, lo_i) < min(1, hi_j)``, checked as
    ``lo_i < hi_j`` for every pair by integer cross-multiplication.
    """
    o = jnp.asarray(offset, jnp.int32)
    c = jnp.asarray(cell, jnp.int32)
    pos, zero = o > 0, o == 0
    den = jnp.where(zero, 1, 2 * jnp.abs(o))
    lo_n = jnp.where(zero, -1, jnp.where(pos, 2 * c - 1, -(2 * c + 1)))
    hi_n = jnp.where(zero, 2, jnp.where(pos, 2 * c + 1, -(2 * c - 1)))
    ok = jnp.all(~zero | (c == 0), axis=-1)
    one = jnp.ones(c.shape[:-1] + (1,), jnp.int32)
    lo_n = jnp.concatenate([lo_n, 0 * one], -1)                     # [..., 4]: + the segment (0, 1)
    hi_n = jnp.concatenate([hi_n, one], -1)
    den = jnp.broadcast_to(den, c.shape)
    den = jnp.concatenate([den, one], -1)
    pairs = lo_n[..., :, None] * den[..., None, :] < hi_n[..., None, :] * den[..., :, None]
    return ok & jnp.all(pairs, axis=(-2, -1))


def occluded(obstacle_mask: jax.Array, n: int, layers: int, pos: jax.Array,
             offset: jax.Array) -> jax.Array:
    """bool: an obstacle voxel blocks the segment from the voxel ``pos`` (int32[3])
    to ``pos + offset`` (see the module docstring).

    Args:
      obstacle_mask: bool[n ** 3], by flat index.  n: static grid size.
      layers: static march length (:func:`march_layers`); offsets whose dominant
        component exceeds ``layers + 1`` are only partly marched.
      pos, offset: int32[3].
    """
    off = jnp.asarray(offset, jnp.int32)
    mag = jnp.abs(off)
    a = jnp.argmax(mag)
    big = jnp.maximum(mag[a], 1)
    sign = jnp.where(off[a] < 0, -1, 1)
    s = jnp.arange(1, layers + 1, dtype=jnp.int32)                   # [S]
    centre = jnp.floor_divide(2 * off[None, :] * s[:, None] + big, 2 * big)
    centre = jnp.where(jnp.arange(3)[None, :] == a, sign * s[:, None], centre)
    cells = centre[:, None, :] + jnp.asarray(_LATERAL9)[a][None]     # [S, 9, 3]
    meets = segment_meets_voxel(off, cells)
    w = jnp.asarray(pos, jnp.int32) + cells
    inside = jnp.all((w >= 0) & (w < n), axis=-1)
    blocked = obstacle_mask[voxel_index(jnp.clip(w, 0, n - 1), n)]
    return jnp.any(meets & inside & blocked & (s < mag[a])[:, None])


@functools.partial(jax.jit, static_argnums=(1, 2))
def visible(obstacle_mask: jax.Array, n: int, layers: int, tan_half: jax.Array,
            near: jax.Array, far: jax.Array, pos: jax.Array, direction: jax.Array,
            voxel: jax.Array) -> jax.Array:
    """bool: voxel ``voxel`` (int32 flat index) is in the frustum of the camera at
    ``pos`` (int32[3]) looking along ``direction`` and not occluded.

    Jitted (``n`` and ``layers`` static): a search traces it once per grid and
    argument shapes, not at every step, belief update and tree node that asks."""
    chex.assert_shape(obstacle_mask, (n ** 3,))
    chex.assert_shape(pos, (3,))
    chex.assert_rank(voxel, 0)
    off = voxel_coords(voxel, n) - jnp.asarray(pos, jnp.int32)
    return (in_frustum(off, direction, tan_half, near, far)
            & ~occluded(obstacle_mask, n, layers, pos, off))
