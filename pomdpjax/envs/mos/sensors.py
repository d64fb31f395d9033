"""Multi-object search sensors: the sensor string, and the cells a sensor covers.

Sensor strings are pomdp-py's::

    laser fov=90 min_range=1 max_range=4 angle_increment=0.5 occlusion_enabled=False
    proximity radius=4 occlusion_enabled=False

``fov`` and ``angle_increment`` are in degrees. A proximity sensor is pomdp-py's
laser with ``fov=360``, ``min_range=0.1``, ``max_range=radius`` and an angle
increment of 5 degrees with occlusion, 0.25 without.

Geometry (pomdp-py's ``Laser2DSensor``): from the robot at ``(rx, ry)`` facing
direction ``d`` (angle ``d * pi / 2``: 0 east, 1 south, 2 west, 3 north; y grows
south), a cell ``(x, y)`` has distance ``hypot(x - rx, y - ry)`` and bearing
``(atan2(y - ry, x - rx) - d * pi / 2) mod 2 pi``. Two regions:

* **in range** (pomdp-py's ``within_range``, used by the observation model): the
  distance is in ``[min_range, max_range]`` and the bearing within ``fov / 2`` of
  the heading;
* **on a beam** (pomdp-py's ``valid_beam``, used by Find): the distance is in range
  and the bearing, rounded to 2 decimals, is one of the beam angles (``fov / 2 /
  angle_increment`` evenly spaced angles each side of the heading, rounded to 2
  decimals). Large increments leave gaps between beams.

With occlusion, a cell is hidden when an obstacle on a beam has the same rounded
bearing and is strictly nearer (pomdp-py keeps the nearest object per beam; here
only obstacles occlude, so objects stay independent).

The geometry depends only on the offset and the direction, so :func:`build_fan`
computes it once on the host in float64 with pomdp-py's formulas (tables over
offsets ``|dx|, |dy| <= floor(max_range)``), and :func:`cells_in_view` looks cells
up in those tables: pure JAX, jit- and vmap-able, no loop over cells.
"""
from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

from pomdpjax.pytree import device_array, pytree_dataclass, static_field

__all__ = ["SensorConfig", "parse_sensor", "laser_sensor", "proximity_sensor", "Fan",
           "build_fan", "cells_in_view", "view_mask", "DEFAULT_SENSOR"]

#: The benchmark's sensor (pomdp-py's MOS demo): 90-degree fan, range 1-4.
DEFAULT_SENSOR = "laser fov=90 min_range=1 max_range=4 angle_increment=0.5 occlusion_enabled=False"

_KEYS = {"laser": ("fov", "min_range", "max_range", "angle_increment", "occlusion_enabled"),
         "proximity": ("radius", "occlusion_enabled")}


@dataclasses.dataclass(frozen=True)
class SensorConfig:
    """A laser fan (a proximity sensor is stored as its equivalent fan).

    Attributes:
      kind: ``"laser"`` or ``"proximity"`` (as written).
      fov: degrees in (0, 360].  min_range: >= 0.  max_range: > 0, >= min_range.
      angle_increment: degrees, > 0.  occlusion: obstacles hide cells behind them.
    """

    kind: str
    fov: float
    min_range: float
    max_range: float
    angle_increment: float
    occlusion: bool = False

    def __post_init__(self) -> None:
        if not 0.0 < self.fov <= 360.0:
            raise ValueError(f"sensor: fov must be in (0, 360] degrees, got {self.fov:g}")
        if self.max_range <= 0.0:
            raise ValueError(f"sensor: max_range must be > 0, got {self.max_range:g}")
        if self.min_range < 0.0:
            raise ValueError(f"sensor: min_range must be >= 0, got {self.min_range:g}")
        if self.min_range > self.max_range:
            raise ValueError(f"sensor: min_range ({self.min_range:g}) must be <= max_range "
                             f"({self.max_range:g})")
        if self.angle_increment <= 0.0:
            raise ValueError(f"sensor: angle_increment must be > 0 degrees, got {self.angle_increment:g}")


def laser_sensor(fov: float = 90, min_range: float = 1, max_range: float = 5,
                 angle_increment: float = 5, occlusion: bool = False) -> SensorConfig:
    """A laser fan (pomdp-py's ``Laser2DSensor`` defaults)."""
    return SensorConfig("laser", float(fov), float(min_range), float(max_range),
                        float(angle_increment), bool(occlusion))


def proximity_sensor(radius: float = 5, occlusion: bool = False) -> SensorConfig:
    """pomdp-py's ``ProximitySensor``: a 360-degree fan from 0.1 to ``radius``."""
    if radius <= 0:
        raise ValueError(f"sensor: radius must be > 0, got {radius:g}")
    return SensorConfig("proximity", 360.0, 0.1, float(radius), 5.0 if occlusion else 0.25,
                        bool(occlusion))


def _value(kind: str, key: str, text: str) -> float | bool:
    if key == "occlusion_enabled":
        low = text.lower()
        if low in ("true", "1"):
            return True
        if low in ("false", "0"):
            return False
        raise ValueError(f"sensor: occlusion_enabled must be True or False, got {text!r}")
    try:
        return float(text)
    except ValueError:
        raise ValueError(f"sensor: {kind} setting {key} must be a number, got {text!r}") from None


def parse_sensor(text: str) -> SensorConfig:
    """Parse a sensor string (see the module docstring).

    Raises:
      ValueError: an unknown sensor type or setting (naming it and the valid ones),
        a token without ``=``, a value that is not a number, and the range checks
        of :class:`SensorConfig`.
    """
    if isinstance(text, SensorConfig):
        return text
    if not isinstance(text, str) or not text.split():
        raise ValueError(f"sensor: expected a string such as {DEFAULT_SENSOR!r}, got {text!r}")
    kind, *tokens = text.split()
    if kind not in _KEYS:
        raise ValueError(f"sensor: unknown sensor type {kind!r}; expected 'laser' or 'proximity'")
    settings: dict[str, float | bool] = {}
    for tok in tokens:
        key, sep, val = tok.partition("=")
        if not sep:
            raise ValueError(f"sensor: expected key=value, got {tok!r}")
        if key not in _KEYS[kind]:
            raise ValueError(f"sensor: unknown {kind} setting {key!r}; valid settings: "
                             f"{', '.join(_KEYS[kind])}")
        settings[key] = _value(kind, key, val)
    occ = bool(settings.pop("occlusion_enabled", False))
    if kind == "proximity":
        return proximity_sensor(settings.get("radius", 5.0), occ)
    return laser_sensor(settings.get("fov", 90.0), settings.get("min_range", 1.0),
                        settings.get("max_range", 5.0), settings.get("angle_increment", 5.0), occ)


@pytree_dataclass
class Fan:
    """A sensor's geometry tables, indexed ``[direction, dy + radius, dx + radius]``.

    Attributes:
      in_range: bool[4, D, D], pomdp-py's ``within_range`` (D = 2 * radius + 1).
      on_beam: bool[4, D, D], pomdp-py's ``valid_beam``.
      beam_key: int32[4, D, D], the bearing rounded to 2 decimals, times 100.
      radius: static int, ``floor(max_range)``.  occlusion: static bool.
    """

    in_range: jax.Array
    on_beam: jax.Array
    beam_key: jax.Array
    radius: int = static_field()
    occlusion: bool = static_field(default=False)


def _beam_set(cfg: SensorConfig) -> set:
    """pomdp-py's beam angles: rounded linspace over each half of the fan."""
    fov, inc = cfg.fov * math.pi / 180.0, cfg.angle_increment * math.pi / 180.0
    halves = ((0, fov / 2), (2 * math.pi - fov / 2, 2 * math.pi))
    return {round(th, 2) for lo, hi in halves
            for th in np.linspace(lo, hi, int(round((hi - lo) / inc)))}


def build_fan(cfg: SensorConfig) -> Fan:
    """The :class:`Fan` of ``cfg``, computed on the host with pomdp-py's float64 maths."""
    r = int(math.floor(cfg.max_range))
    d = 2 * r + 1
    fov = cfg.fov * math.pi / 180.0
    beams = _beam_set(cfg)
    headings = (0, math.pi / 2, math.pi, 3 * math.pi / 2)     # pomdp-py's E, S, W, N thetas
    in_range = np.zeros((4, d, d), bool)
    on_beam = np.zeros((4, d, d), bool)
    key = np.zeros((4, d, d), np.int32)
    for k, th in enumerate(headings):
        for dy in range(-r, r + 1):
            for dx in range(-r, r + 1):
                dist = math.sqrt(dx ** 2 + dy ** 2)
                bearing = (math.atan2(dy, dx) - th) % (2 * math.pi)
                near = cfg.min_range <= dist <= cfg.max_range
                inside = 0 <= bearing <= fov / 2 or 2 * math.pi - fov / 2 <= bearing <= 2 * math.pi
                in_range[k, dy + r, dx + r] = near and inside
                on_beam[k, dy + r, dx + r] = near and round(bearing, 2) in beams
                key[k, dy + r, dx + r] = int(round(round(bearing, 2) * 100))
    return Fan(device_array(in_range, bool), device_array(on_beam, bool),
               device_array(key, np.int32), radius=r, occlusion=cfg.occlusion)


def _lookup(fan: Fan, table: jax.Array, pose: jax.Array, cells: jax.Array, width: int):
    """(value of ``table`` at each cell's offset, inside the table, dist^2, beam key)."""
    x, y = cells % width, cells // width
    dx, dy = x - pose[0], y - pose[1]
    r = fan.radius
    inside = (jnp.abs(dx) <= r) & (jnp.abs(dy) <= r)
    iy, ix = jnp.clip(dy + r, 0, 2 * r), jnp.clip(dx + r, 0, 2 * r)
    d = jnp.clip(pose[2], 0, 3)
    return (table[d, iy, ix] & inside, inside, dx * dx + dy * dy,
            fan.beam_key[d, iy, ix])


def cells_in_view(fan: Fan, pose: jax.Array, cells: jax.Array, width: int,
                  obstacle_cells: jax.Array, region: str = "in_range") -> jax.Array:
    """Whether each cell is covered by the sensor.

    Args:
      fan: the sensor's tables.  pose: int32[3] ``(x, y, direction)``.
      cells: int32 array (any shape) of flat cell indices ``y * width + x``.
      width: static grid width.  obstacle_cells: int32[n] obstacle cells (the
        occluders; unused without occlusion).
      region: static, ``"in_range"`` (observation) or ``"on_beam"`` (Find).

    Returns:
      bool array of ``cells``' shape.
    """
    if region not in ("in_range", "on_beam"):
        raise ValueError(f"cells_in_view: region must be 'in_range' or 'on_beam', got {region!r}")
    pose = jnp.asarray(pose, jnp.int32)
    cells = jnp.asarray(cells, jnp.int32)
    hit, _, d2, key = _lookup(fan, getattr(fan, region), pose, cells, width)
    obstacle_cells = jnp.asarray(obstacle_cells, jnp.int32)
    if not fan.occlusion or obstacle_cells.shape[0] == 0:
        return hit
    o_beam, _, o_d2, o_key = _lookup(fan, fan.on_beam, pose, obstacle_cells, width)
    blocked = jnp.any(o_beam & (o_key == key[..., None]) & (o_d2 < d2[..., None]), axis=-1)
    return hit & ~blocked


def view_mask(fan: Fan, pose: jax.Array, width: int, length: int, obstacle_cells: jax.Array,
              region: str = "in_range") -> jax.Array:
    """bool[width * length]: :func:`cells_in_view` of every cell."""
    return cells_in_view(fan, pose, jnp.arange(width * length, dtype=jnp.int32), width,
                         obstacle_cells, region)
