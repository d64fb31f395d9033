"""The MJCF scene of the 3D object search, generated from parameters.

A cubic room of ``n`` voxels per side (``room = n * voxel`` metres; the height is
the room's side too) holds a mobile robot, furniture (boxes: tables and shelves)
and ``num_targets`` target objects (boxes). Voxel ``(i, j, k)`` has its centre at
``((i + 1/2) voxel, (j + 1/2) voxel, (k + 1/2) voxel)`` metres.

The robot (every geom of it in geom group 1, which rays skip; none collides)::

    base      slide "base_x" (x = qpos, m), slide "base_y", hinge "base_yaw" (z)
    torso     slide "torso"  (the camera's height = qpos, m)
    pan       hinge "pan"    (about z; 0 looks along +x, pi/2 along +y)
    tilt      hinge "tilt"   (about -y; pi/2 looks up, -pi/2 down)
    camera    "eye" on the pan and tilt axes, so its position does not depend on them

Each joint has a position actuator of the same name. The physics is kinematic in
spirit: gravity is off and the constraint solver is disabled (no contacts, no
joint limits: the actuators' control ranges keep the robot in the room), so a
step has no collision detection. Gains are tuned after compiling, per joint, to a
critically damped response of angular frequency ``omega`` (see :func:`build_model`).

Targets are mocap bodies ``target{i}`` with one box geom ``target{i}`` each; their
positions are data (``mocap_pos``), so one compiled model serves every placement.
One ``<material>`` is declared: MJX's ray casting fails on a model with none.
Cylinders and height fields are not used: MJX's rays never hit them.
"""
from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import numpy as np

__all__ = ["Box", "SceneSpec", "small_scene", "large_scene", "scene_xml", "build_model",
           "JOINTS", "CAMERA", "ROBOT_GROUP", "check_spec"]

#: The robot's joints (and actuators), in qpos order.
JOINTS = ("base_x", "base_y", "base_yaw", "torso", "pan", "tilt")
#: The camera's name.
CAMERA = "eye"
#: The geom group of the robot's own geoms (excluded from ray casts).
ROBOT_GROUP = 1


class Box(NamedTuple):
    """A furniture box: ``centre`` and ``half`` (half-sizes), metres."""

    name: str
    centre: tuple[float, float, float]
    half: tuple[float, float, float]


@dataclasses.dataclass(frozen=True)
class SceneSpec:
    """Parameters of a scene.

    Attributes:
      room: side of the (cubic) room, metres, > 0.
      voxel: side of a voxel, metres; must divide ``room``.
      furniture: boxes inside the room.
      num_targets: number of target objects (>= 1).
      target_half: half-size of a target box as a fraction of the voxel, in (0, 0.5).
      timestep: physics timestep, seconds.
      omega: the joints' angular frequency (rad/s) of the tuned actuator response.
      far: the camera's far plane in voxels (> 0); ``None``: the abstract model's
        default for ``n`` (:func:`~pomdpjax.envs.search3d.world.default_far`).
    """

    room: float
    voxel: float
    furniture: tuple[Box, ...] = ()
    num_targets: int = 2
    target_half: float = 0.2
    timestep: float = 0.02
    omega: float = 20.0
    far: float | None = None

    @property
    def n(self) -> int:
        """Voxels per side (``room / voxel``)."""
        return int(round(self.room / self.voxel))


def check_spec(spec: SceneSpec) -> SceneSpec:
    """``spec`` itself, or ``ValueError`` naming the bad setting."""
    if not (spec.room > 0 and spec.voxel > 0):
        raise ValueError(f"SceneSpec: room and voxel must be > 0, got room={spec.room!r}, "
                         f"voxel={spec.voxel!r}")
    ratio = spec.room / spec.voxel
    if abs(ratio - round(ratio)) > 1e-6 * max(1.0, ratio) or round(ratio) < 1:
        raise ValueError(f"SceneSpec: voxel={spec.voxel:g} does not divide room={spec.room:g} "
                         f"(room / voxel = {ratio:g}: expected a positive integer)")
    if isinstance(spec.num_targets, bool) or int(spec.num_targets) < 1:
        raise ValueError(f"SceneSpec: num_targets must be >= 1, got {spec.num_targets!r}")
    if not 0.0 < spec.target_half < 0.5:
        raise ValueError(f"SceneSpec: target_half must be in (0, 0.5), got {spec.target_half!r}")
    if not (spec.timestep > 0 and spec.omega > 0):
        raise ValueError(f"SceneSpec: timestep and omega must be > 0, got {spec.timestep!r}, "
                         f"{spec.omega!r}")
    if spec.far is not None and (isinstance(spec.far, bool) or not spec.far > 0):
        raise ValueError(f"SceneSpec: far must be None or > 0 (voxels), got {spec.far!r}")
    return spec


def _table(name: str, x: float, y: float, hx: float, hy: float, top: float) -> list[Box]:
    """A table: a top slab at height ``top`` and four legs."""
    leg = 0.02
    boxes = [Box(f"{name}_top", (x, y, top - 0.02), (hx, hy, 0.02))]
    for k, (sx, sy) in enumerate([(-1, -1), (-1, 1), (1, -1), (1, 1)]):
        boxes.append(Box(f"{name}_leg{k}", (x + sx * (hx - leg), y + sy * (hy - leg),
                                            (top - 0.04) / 2), (leg, leg, (top - 0.04) / 2)))
    return boxes


def _shelf(name: str, x: float, y: float, hx: float, hy: float, levels: list[float]) -> list[Box]:
    """A shelf against a wall: two side panels and one board per level."""
    height = levels[-1]
    boxes = [Box(f"{name}_side0", (x - hx + 0.01, y, height / 2), (0.01, hy, height / 2)),
             Box(f"{name}_side1", (x + hx - 0.01, y, height / 2), (0.01, hy, height / 2))]
    for k, z in enumerate(levels):
        boxes.append(Box(f"{name}_board{k}", (x, y, z - 0.01), (hx - 0.02, hy, 0.01)))
    return boxes


def _cabinet(name: str, x: int, y: int, v: float) -> list[Box]:
    """A solid cabinet filling voxel ``(x, y, 0)`` (an obstacle voxel of the agent's model)."""
    h = 0.48 * v
    return [Box(name, ((x + 0.5) * v, (y + 0.5) * v, 0.5 * v), (h, h, h))]


def small_scene(num_targets: int = 2) -> SceneSpec:
    """A 2 m room of 4 x 4 x 4 voxels (0.5 m) with a table, a shelf and a cabinet;
    the camera's far plane 7 voxels (3.25 m, a depth camera's range)."""
    v = 0.5
    furniture = (_table("table", 3 * v, 1 * v, 0.45, 0.45, v)
                 + _shelf("shelf", 0.5 * v, 3.75 * v, 0.24, 0.12, [v, 2 * v])
                 + _cabinet("cabinet", 3, 3, v))
    return check_spec(SceneSpec(room=4 * v, voxel=v, furniture=tuple(furniture),
                                num_targets=num_targets, far=7.0))


def large_scene(num_targets: int = 3) -> SceneSpec:
    """A 4 m room of 8 x 8 x 8 voxels (0.5 m) with two tables, two shelves and two
    cabinets; the far plane 7 voxels (3.25 m), as in the small scene."""
    v = 0.5
    furniture = (_cabinet("cabinet0", 7, 0, v) + _cabinet("cabinet1", 0, 7, v)
                 + _table("table0", 2 * v, 2 * v, 0.45, 0.7, v)
                 + _table("table1", 6 * v, 5 * v, 0.7, 0.45, v)
                 + _shelf("shelf0", 6.5 * v, 7.75 * v, 0.45, 0.12, [v, 2 * v, 3 * v])
                 + _shelf("shelf1", 0.25 * v, 5.5 * v, 0.12, 0.45, [v, 2 * v]))
    return check_spec(SceneSpec(room=8 * v, voxel=v, furniture=tuple(furniture),
                                num_targets=num_targets, far=7.0))


def _fmt(v) -> str:
    return " ".join(f"{float(x):.6g}" for x in v)


def _robot_xml(spec: SceneSpec) -> str:
    g = f'group="{ROBOT_GROUP}" contype="0" conaffinity="0" material="robot"'
    return f"""
    <body name="base" pos="0 0 0">
      <joint name="base_x" type="slide" axis="1 0 0" armature="1"/>
      <joint name="base_y" type="slide" axis="0 1 0" armature="1"/>
      <joint name="base_yaw" type="hinge" axis="0 0 1" armature="1"/>
      <geom name="base" type="box" size="0.15 0.15 0.05" pos="0 0 0.05" mass="4" {g}/>
      <body name="torso" pos="0 0 0">
        <joint name="torso" type="slide" axis="0 0 1" armature="1"/>
        <geom name="torso" type="box" size="0.04 0.04 0.04" pos="0 0 -0.1" mass="1" {g}/>
        <body name="pan" pos="0 0 0">
          <joint name="pan" type="hinge" axis="0 0 1" armature="0.1"/>
          <geom name="neck" type="sphere" size="0.03" mass="0.2" {g}/>
          <body name="tilt" pos="0 0 0">
            <joint name="tilt" type="hinge" axis="0 -1 0" armature="0.1"/>
            <geom name="head" type="box" size="0.05 0.06 0.04" mass="0.3" {g}/>
            <camera name="{CAMERA}" pos="0 0 0" xyaxes="0 -1 0 0 0 1" fovy="45"/>
          </body>
        </body>
      </body>
    </body>"""[1:]


def _actuators_xml(spec: SceneSpec) -> str:
    lo, hi = 0.5 * spec.voxel, spec.room - 0.5 * spec.voxel
    ranges = {"base_x": (lo, hi), "base_y": (lo, hi), "base_yaw": (-math.pi, math.pi),
              "torso": (lo, hi), "pan": (-math.pi, math.pi),
              "tilt": (-math.pi / 2, math.pi / 2)}
    return "\n".join(f'    <position name="{j}" joint="{j}" kp="1" ctrllimited="true" '
                     f'ctrlrange="{ranges[j][0]:.6g} {ranges[j][1]:.6g}"/>' for j in JOINTS)


def scene_xml(spec: SceneSpec) -> str:
    """The MJCF text of ``spec`` (see the module docstring)."""
    spec = check_spec(spec)
    r, h = spec.room, spec.room
    t = 0.05
    walls = [("wall_xm", (-t, r / 2, h / 2), (t, r / 2 + 2 * t, h / 2)),
             ("wall_xp", (r + t, r / 2, h / 2), (t, r / 2 + 2 * t, h / 2)),
             ("wall_ym", (r / 2, -t, h / 2), (r / 2, t, h / 2)),
             ("wall_yp", (r / 2, r + t, h / 2), (r / 2, t, h / 2)),
             ("ceiling", (r / 2, r / 2, h + t), (r / 2 + 2 * t, r / 2 + 2 * t, t))]
    static = "\n".join(f'    <geom name="{n}" type="box" pos="{_fmt(c)}" size="{_fmt(s)}" '
                       f'material="wall"/>' for n, c, s in walls)
    furn = "\n".join(f'    <geom name="{b.name}" type="box" pos="{_fmt(b.centre)}" '
                     f'size="{_fmt(b.half)}" material="furniture"/>' for b in spec.furniture)
    half = spec.target_half * spec.voxel
    targets = "\n".join(
        f'    <body name="target{i}" mocap="true" pos="{_fmt((spec.voxel / 2,) * 3)}">\n'
        f'      <geom name="target{i}" type="box" size="{_fmt((half,) * 3)}" '
        f'contype="0" conaffinity="0" group="2" material="target"/>\n    </body>'
        for i in range(spec.num_targets))
    return f"""<mujoco model="search3d">
  <compiler angle="radian"/>
  <option timestep="{spec.timestep:.6g}" gravity="0 0 0">
    <flag constraint="disable" contact="disable"/>
  </option>
  <asset>
    <material name="wall" rgba="0.8 0.8 0.75 1"/>
    <material name="furniture" rgba="0.55 0.35 0.2 1"/>
    <material name="target" rgba="0.9 0.1 0.1 1"/>
    <material name="robot" rgba="0.2 0.3 0.8 1"/>
  </asset>
  <worldbody>
    <geom name="floor" type="plane" size="{_fmt((r / 2 + 0.2, r / 2 + 0.2, 0.1))}" pos="{_fmt((r / 2, r / 2, 0))}" material="wall"/>
{static}
{furn}
{targets}
{_robot_xml(spec)}
  </worldbody>
  <actuator>
{_actuators_xml(spec)}
  </actuator>
</mujoco>
"""


def build_model(spec_or_xml: SceneSpec | str, omega: float | None = None):
    """Compile the scene into a ``mujoco.MjModel`` with tuned actuators.

    Each joint ``j`` gets ``kp_j = omega**2 * M_jj`` and damping ``2 * omega * M_jj``
    (a critically damped response; ``M_jj`` the diagonal of the joint-space inertia
    at the model's reference pose, armature included), so every joint settles to its
    target in about ``8 / omega`` seconds whatever its inertia.

    Args:
      spec_or_xml: a :class:`SceneSpec` or MJCF text (``omega`` then defaults to 20).
      omega: rad/s; default the spec's.

    Raises:
      ImportError: mujoco is not installed.
      ValueError: the spec's settings (see :func:`check_spec`), ``omega <= 0``.
    """
    import mujoco

    if isinstance(spec_or_xml, SceneSpec):
        xml, w = scene_xml(spec_or_xml), spec_or_xml.omega
    else:
        xml, w = str(spec_or_xml), 20.0
    w = float(w if omega is None else omega)
    if not w > 0:
        raise ValueError(f"build_model: omega must be > 0, got {w!r}")
    m = mujoco.MjModel.from_xml_string(xml)
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    full = np.zeros((m.nv, m.nv))
    mujoco.mj_fullM(m, d, full)
    diag = np.diag(full).copy()
    for a in range(m.nu):
        dof = m.jnt_dofadr[m.actuator_trnid[a, 0]]
        kp = w * w * diag[dof]
        m.actuator_gainprm[a, 0] = kp
        m.actuator_biasprm[a, 1] = -kp
        m.dof_damping[dof] = 2.0 * w * diag[dof]
    return m
