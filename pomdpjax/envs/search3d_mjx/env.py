"""The 3D object search environment executed through MuJoCo MJX physics.

:class:`MjxSearch3D` is the *environment* model of the abstract voxel search
(:mod:`pomdpjax.envs.search3d`): the same 13 actions, rewards and observation
format, but the robot's moves and looks are executed by driving the scene's
position actuators through ``mjx.step`` (:func:`~.physics.execute`), the robot's
observed pose is the camera pose MJX reached rounded to the voxel grid, and what
the camera sees is decided by the frustum and MJX ray casts against the scene's
furniture (:func:`~.physics.visible`), not by obstacle voxels. The agent plans
with the abstract model (:func:`agent`), whose obstacle voxels are the voxels
whose centre lies inside a furniture box.

State: :class:`~pomdpjax.models.objects.ObjectState` with robot :class:`MjxRobot`
``(pos int32[3], direction int32, qpos float32[nq], qvel float32[nv], seen bool[k])``
and objects :class:`~pomdpjax.envs.search3d.Search3DObject` ``(voxel int32[k],
found bool[k])``; ``seen`` is what the camera sees from the state's physical pose.
"""
from __future__ import annotations

import dataclasses
import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from pomdpjax.envs import search3d
from pomdpjax.envs.search3d import DETECT, DIRECTIONS, NULL, Search3DObject, Search3DObjectObs, Search3DRobot
from pomdpjax.envs.search3d_mjx import physics
from pomdpjax.envs.search3d_mjx.scene import CAMERA, JOINTS, SceneSpec, build_model, check_spec
from pomdpjax.models.objects import ObjectObservation, ObjectState
from pomdpjax.models.protocol import POMDP, check_action
from pomdpjax.pytree import pytree_dataclass, static_field

__all__ = ["MjxRobot", "MjxSearch3D", "MjxScene", "make_search3d_mjx", "agent", "PAN_TILT",
           "joint_targets", "obstacle_voxels", "scene_view_blocked", "check_mjcf"]

#: (pan, tilt) in radians of each camera direction 0..5 (+x, -x, +y, -y, +z, -z).
PAN_TILT = np.array([[0.0, 0.0], [math.pi, 0.0], [math.pi / 2, 0.0], [-math.pi / 2, 0.0],
                     [0.0, math.pi / 2], [0.0, -math.pi / 2]], np.float32)


@pytree_dataclass
class MjxRobot:
    """The robot: the abstract ``pos`` int32[3] and ``direction`` int32 (the camera
    pose MJX reached, rounded), the physics ``qpos`` float32[nq] and ``qvel``
    float32[nv], and ``seen`` bool[k] (each target visible from this pose)."""

    pos: jax.Array
    direction: jax.Array
    qpos: jax.Array
    qvel: jax.Array
    seen: jax.Array


class MjxScene:
    """A compiled scene (static: hashed by identity): ``mj`` the ``mujoco.MjModel``,
    ``m`` its ``mjx.Model``, ``target_geoms`` int32[k] the targets' geom ids,
    ``camera`` the camera id, ``voxel`` metres, ``n`` voxels per side."""

    def __init__(self, mj: Any, voxel: float, n: int, num_targets: int) -> None:
        mjx = physics._mjx()

        self.mj, self.m = mj, mjx.put_model(mj)
        self.voxel, self.n = float(voxel), int(n)
        self.camera = int(mj.camera(CAMERA).id)
        self.target_geoms = np.array([mj.geom(f"target{i}").id for i in range(num_targets)],
                                     np.int32)


def check_mjcf(mj: Any, num_targets: int) -> None:
    """``ValueError`` naming what a scene model lacks: the joints of
    :data:`~.scene.JOINTS` (in that qpos order, one position actuator each), the
    camera ``eye``, mocap bodies ``target{i}`` each with a geom ``target{i}``."""
    import mujoco

    names = [mj.joint(j).name for j in range(mj.njnt)]
    missing = [j for j in JOINTS if j not in names]
    if missing:
        raise ValueError(f"search3d_mjx: the MJCF has no joint {missing[0]!r} (expected the joints "
                         f"{', '.join(JOINTS)}; found {', '.join(names) or 'none'})")
    if [mj.joint(j).qposadr[0] for j in JOINTS] != list(range(len(JOINTS))):
        raise ValueError(f"search3d_mjx: the joints {', '.join(JOINTS)} must come first, in that "
                         "order, one qpos each")
    acts = [int(mj.actuator_trnid[a, 0]) for a in range(mj.nu)]
    if acts != [mj.joint(j).id for j in JOINTS]:
        raise ValueError("search3d_mjx: the MJCF needs one position actuator per joint "
                         f"({', '.join(JOINTS)}, in that order), got {mj.nu} actuators")
    if mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_CAMERA, CAMERA) < 0:
        raise ValueError(f"search3d_mjx: the MJCF has no camera {CAMERA!r}")
    for i in range(num_targets):
        b = mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_BODY, f"target{i}")
        g = mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_GEOM, f"target{i}")
        if b < 0 or mj.body_mocapid[b] != i or g < 0:
            raise ValueError(f"search3d_mjx: the MJCF needs a mocap body 'target{i}' (mocap id {i}) "
                             f"with a geom 'target{i}' ({num_targets} targets)")
    if mj.nmat < 1:
        raise ValueError("search3d_mjx: the MJCF declares no <material> (MJX's ray casts fail "
                         "without one)")


def obstacle_voxels(mj: Any, n: int, voxel: float) -> tuple[tuple[int, int, int], ...]:
    """The voxels whose centre lies inside a static box geom of ``mj`` (the
    furniture; walls and floor lie outside the room), as ``(x, y, z)``."""
    import mujoco

    d = mujoco.MjData(mj)
    mujoco.mj_kinematics(mj, d)
    idx = np.stack(np.meshgrid(*[np.arange(n)] * 3, indexing="ij"), -1).reshape(-1, 3)
    centres = (idx + 0.5) * voxel
    inside = np.zeros(len(idx), bool)
    for g in range(mj.ngeom):
        if mj.geom_type[g] != mujoco.mjtGeom.mjGEOM_BOX or mj.body_weldid[mj.geom_bodyid[g]] != 0:
            continue
        local = (centres - d.geom_xpos[g]) @ d.geom_xmat[g].reshape(3, 3)
        inside |= np.all(np.abs(local) < mj.geom_size[g][None, :], axis=-1)
    return tuple(tuple(int(c) for c in p) for p in idx[inside])


def scene_view_blocked(mj: Any, n: int, voxel: float, target: str = "target0") -> np.ndarray:
    """bool[C, C] (``C = n ** 3``): row ``p``, column ``v``: the scene's furniture
    occludes a target at voxel ``v`` from a camera at the centre of voxel ``p``.

    The test of :func:`~.physics.visible` without the other targets: one ray from
    the centre of ``p`` towards the centre of ``v`` (``mujoco.mj_multiRay``, robot
    and target geom groups skipped) is blocked when its first hit comes before the
    ray enters the box of geom ``target`` (the target's box, half sizes
    ``geom_size``) centred at ``v``. The diagonal (a camera never sees its own
    voxel) is False.
    """
    import mujoco

    from pomdpjax.envs.search3d_mjx.scene import ROBOT_GROUP

    g = mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_GEOM, target)
    if g < 0:
        raise ValueError(f"scene_view_blocked: the MJCF has no geom {target!r}")
    half = np.asarray(mj.geom_size[g], np.float64)
    group = int(mj.geom_group[g])
    groups = np.array([0 if k in (ROBOT_GROUP, group) else 1 for k in range(6)], np.uint8)
    d = mujoco.MjData(mj)
    mujoco.mj_kinematics(mj, d)
    idx = np.stack(np.meshgrid(*[np.arange(n)] * 3, indexing="ij"), -1).reshape(-1, 3)
    idx = idx[np.lexsort((idx[:, 0], idx[:, 1], idx[:, 2]))]            # flat order (z n + y) n + x
    centres = (idx + 0.5) * float(voxel)
    c = len(idx)
    blocked = np.zeros((c, c), bool)
    geomid = np.zeros(c, np.int32)
    dist = np.zeros(c, np.float64)
    for p in range(c):
        rel = centres - centres[p]
        length = np.linalg.norm(rel, axis=-1)
        unit = rel / np.maximum(length, 1e-12)[:, None]
        unit[p] = (1.0, 0.0, 0.0)
        mujoco.mj_multiRay(mj, d, centres[p], unit.reshape(-1).copy(), groups, True, -1,
                           geomid, dist, None, c, 10.0 * n * float(voxel))
        # the ray enters the target's box at the largest per-axis slab entry
        with np.errstate(divide="ignore", invalid="ignore"):
            slab = np.where(np.abs(unit) > 1e-12, (np.abs(rel) - half) / np.abs(unit), -np.inf)
        entry = np.max(slab, axis=-1)
        blocked[p] = (geomid >= 0) & (dist >= 0) & (dist < entry)
        blocked[p, p] = False
    return blocked


def joint_targets(pos: jax.Array, direction: jax.Array, voxel: float) -> jax.Array:
    """float32[6] actuator targets (qpos order of :data:`~.scene.JOINTS`) that put the
    camera at the centre of voxel ``pos`` int32[3] looking along ``direction``."""
    c = (jnp.asarray(pos, jnp.float32) + 0.5) * voxel
    pt = jnp.asarray(PAN_TILT)[jnp.clip(jnp.asarray(direction, jnp.int32), 0, 5)]
    return jnp.stack([c[0], c[1], jnp.float32(0.0), c[2], pt[0], pt[1]])


@pytree_dataclass
class MjxSearch3D(POMDP):
    """The MJX environment of 3D object search (see the module docstring); build
    with :func:`make_search3d_mjx`.

    Attributes:
      abstract: the abstract environment model (``prior="world"``): the world
        (targets, start, obstacle voxels), sensor, costs and rewards.
      scene: static :class:`MjxScene`.
      substeps: static int, ``mjx.step`` calls per action.
      far_m: static float, the metric far plane (see :func:`make_search3d_mjx`).
    """

    abstract: search3d.Search3DPOMDP
    scene: MjxScene = static_field()
    substeps: int = static_field(default=25)
    far_m: float = static_field(default=1.0)

    num_actions = search3d.NUM_ACTIONS

    @property
    def discount(self) -> float:
        return self.abstract.discount

    @property
    def num_objects(self) -> int:
        return self.abstract.n_targets

    # ----- physics ------------------------------------------------------------------
    def data(self, robot: MjxRobot, voxels: jax.Array) -> Any:
        """``mjx.Data`` of ``robot``'s qpos / qvel with the targets at the centres of
        ``voxels`` int32[k], positions refreshed."""
        mjx = physics._mjx()

        m = self.scene.m
        xyz = search3d.voxel_coords(voxels, self.abstract.n).astype(jnp.float32)
        d = mjx.make_data(m).replace(qpos=robot.qpos, qvel=robot.qvel,
                                     mocap_pos=(xyz + 0.5) * self.scene.voxel)
        return physics.refresh(m, d)

    def _observe_pose(self, d: Any, voxels: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
        """(pos int32[3], direction int32, seen bool[k]) from the camera pose in ``d``."""
        s = self.scene
        cpos, rot = physics.camera_pose(s.m, d, s.camera)
        pos = jnp.clip(jnp.round(cpos / s.voxel - 0.5), 0, s.n - 1).astype(jnp.int32)
        view = -rot[:, 2]
        direction = jnp.argmax(jnp.asarray(DIRECTIONS, jnp.float32) @ view).astype(jnp.int32)
        pts = (search3d.voxel_coords(voxels, s.n).astype(jnp.float32) + 0.5) * s.voxel
        fov = 2.0 * jnp.degrees(jnp.arctan(self.abstract.tan_half_fov))
        seen = physics.visible(s.m, d, pts, self.far_m, jnp.asarray(s.target_geoms), s.camera,
                               fov_deg=fov, near=self.abstract.near * s.voxel)
        return pos, direction, seen

    # ----- protocol ---------------------------------------------------------------
    def init_state(self, key: jax.Array) -> ObjectState:
        """The world's true start: robot at its start voxel and direction, at rest.

        Jitted (one compiled program per scene): called eagerly, the physics
        set-up would otherwise dispatch, and compile, op by op."""
        del key
        return _start_state(self)

    def _start_state(self) -> ObjectState:
        a = self.abstract
        q = joint_targets(a.robot_start, a.start_direction, self.scene.voxel)
        nq, nv = self.scene.mj.nq, self.scene.mj.nv
        qpos = jnp.zeros((nq,), jnp.float32).at[:6].set(q)
        voxels = jnp.asarray(a.target_voxels, jnp.int32)
        robot = MjxRobot(jnp.asarray(a.robot_start, jnp.int32),
                         jnp.asarray(a.start_direction, jnp.int32), qpos,
                         jnp.zeros((nv,), jnp.float32), jnp.zeros(voxels.shape, bool))
        pos, direction, seen = self._observe_pose(self.data(robot, voxels), voxels)
        robot = dataclasses.replace(robot, pos=pos, direction=direction, seen=seen)
        return ObjectState(robot, Search3DObject(voxels, jnp.zeros(voxels.shape, bool)))

    def transition(self, key: jax.Array, state: ObjectState, action: jax.Array) -> ObjectState:
        """Command the abstract model's next pose, execute it through physics, read
        the pose reached; DETECT finds the unfound targets seen before the step.

        Jitted (one traced program per scene and shapes): the physics is traced
        once however often a step is traced (a single episode, a ``vmap``-ed batch,
        ``eval_shape``), and an eager call does not dispatch op by op."""
        check_action(action, self.num_actions)
        return _transition(self, key, state, jnp.asarray(action, jnp.int32))

    def _transition(self, key: jax.Array, state: ObjectState, a: jax.Array) -> ObjectState:
        r = state.robot
        goal = self.abstract.robot_transition(key, Search3DRobot(r.pos, r.direction), a)
        voxels = state.objects.voxel
        targets = joint_targets(goal.pos, goal.direction, self.scene.voxel)
        d2 = physics.execute(self.scene.m, self.data(r, voxels), targets, self.substeps)
        pos, direction, seen = self._observe_pose(d2, voxels)
        found = state.objects.found | ((a == DETECT) & r.seen)
        robot = MjxRobot(pos, direction, d2.qpos, d2.qvel, seen)
        return ObjectState(robot, Search3DObject(voxels, found))

    def observe(self, key: jax.Array, next_state: ObjectState, action: jax.Array) -> ObjectObservation:
        """The abstract model's format: after a LOOK, each target seen is detected at
        its voxel with probability ``alpha / (alpha + beta)`` (one uniform per
        target, keys ``split(key, k)``), else ``-1``."""
        a = jnp.asarray(action, jnp.int32)
        ab = self.abstract
        q = ab.alpha / (ab.alpha + ab.beta)
        u = jax.vmap(jax.random.uniform)(jax.random.split(key, self.num_objects))
        look = (a >= 6) & (a < 12)
        r, objs = next_state.robot, next_state.objects
        hit = look & r.seen & (u < q)
        z = jnp.where(hit, objs.voxel, NULL).astype(jnp.int32)
        return ObjectObservation(Search3DRobot(r.pos, r.direction),
                                 Search3DObjectObs(z, jnp.asarray(objs.found, bool)))

    def reward(self, state: ObjectState, action: jax.Array, next_state: ObjectState) -> jax.Array:
        """The abstract model's reward (it reads only the found flags)."""
        return self.abstract.reward(state, action, next_state)

    def is_terminal(self, state: ObjectState) -> jax.Array:
        return self.abstract.is_terminal(state)

    def legal_actions(self, state: ObjectState) -> jax.Array:
        r = state.robot
        return self.abstract.legal_actions(ObjectState(Search3DRobot(r.pos, r.direction),
                                                       state.objects))


_start_state = jax.jit(MjxSearch3D._start_state)
_transition = jax.jit(MjxSearch3D._transition)


def agent(env: MjxSearch3D, occlusion: bool = True) -> search3d.Search3DPOMDP:
    """The abstract model the agent plans with: uniform prior over the free voxels,
    obstacle voxels from the furniture and the scene's occlusion as
    ``view_blocked`` (:func:`scene_view_blocked`: thin table tops, shelf boards and
    panels block the agent's views as they block the camera's);
    ``occlusion=False``: occlusion by the obstacle voxels only."""
    if not isinstance(env, MjxSearch3D):
        raise TypeError(f"search3d_mjx.agent: expected an MjxSearch3D, got {type(env).__name__}")
    if not isinstance(occlusion, bool):
        raise TypeError(f"search3d_mjx.agent: occlusion must be a bool, got {occlusion!r}")
    model = search3d.agent(env.abstract)
    if not occlusion:
        return model
    blocked = _view_blocked_cached(env.scene)
    return dataclasses.replace(model, view_blocked=jnp.asarray(blocked))


def _view_blocked_cached(scene: MjxScene) -> np.ndarray:
    """:func:`scene_view_blocked` of ``scene``, computed once per scene."""
    table = getattr(scene, "_view_blocked", None)
    if table is None:
        table = scene_view_blocked(scene.mj, scene.n, scene.voxel)
        scene._view_blocked = table
    return table


def _far_metres(far: float, voxel: float) -> float:
    """The abstract camera sees depths ``< far`` voxels; voxel depths are integers,
    so the metric far plane sits half a voxel past the last integer depth seen."""
    return (math.ceil(far) - 0.5) * voxel


def make_search3d_mjx(spec: SceneSpec | str = "small", *, targets=None, robot=None,
                      direction: int = 0, far: float | None = None, seed: int = 0,
                      substeps: int = 25, mjcf: str | None = None, **settings: Any) -> MjxSearch3D:
    """Build an :class:`MjxSearch3D`.

    Args:
      spec: a :class:`~.scene.SceneSpec`, ``"small"`` (n = 4) or ``"large"`` (n = 8).
      targets: ``(x, y, z)`` voxels of the targets (``spec.num_targets`` of them);
        default a seeded draw over the free voxels.  robot: the start voxel (default
        part of the same draw).  direction: the camera's start direction (0..5).
      far: the far plane in voxels (> 0; default ``spec.far``, 7 for both presets).
      seed: the placement draw's seed.  substeps: ``mjx.step`` calls per action.
      mjcf: optional MJCF text replacing the generated scene (same joint, camera,
        target and material names; checked by :func:`check_mjcf`).
      settings: the abstract model's (``alpha``, ``beta``, costs, ``discount``).

    Raises:
      ValueError: naming the problem: the voxel does not divide the room, a missing
        joint / actuator / camera / target / material, ``far <= 0``, ``substeps < 1``,
        targets inside furniture (see :class:`~pomdpjax.envs.search3d.Search3DWorld`).
    """
    from pomdpjax.envs.search3d_mjx.scene import large_scene, small_scene

    if isinstance(spec, str):
        presets = {"small": small_scene, "large": large_scene}
        if spec not in presets:
            raise ValueError(f"make_search3d_mjx: spec must be a SceneSpec, 'small' or 'large', got {spec!r}")
        spec = presets[spec]()
    spec = check_spec(spec)
    if far is not None and not (isinstance(far, (int, float)) and far > 0):
        raise ValueError(f"make_search3d_mjx: far must be a number > 0 (voxels), got {far!r}")
    if isinstance(substeps, bool) or not isinstance(substeps, int) or substeps < 1:
        raise ValueError(f"make_search3d_mjx: substeps must be an int >= 1, got {substeps!r}")
    mj = build_model(mjcf if mjcf is not None else spec, spec.omega)
    check_mjcf(mj, spec.num_targets)
    n, walls = spec.n, obstacle_voxels(mj, spec.n, spec.voxel)
    blocked = {tuple(p) for p in walls}
    free = [v for v in np.random.default_rng(seed).permutation(n ** 3)
            if (int(v % n), int(v // n % n), int(v // (n * n))) not in blocked]
    xyz = [(int(v % n), int(v // n % n), int(v // (n * n))) for v in free]
    k = spec.num_targets
    targets = tuple(targets) if targets is not None else tuple(xyz[:k])
    robot = tuple(robot) if robot is not None else next(p for p in xyz[k:] if p not in targets)
    world = search3d.Search3DWorld(n, targets, robot, walls, int(direction))
    far = spec.far if far is None else far
    abstract = search3d.environment(search3d.search3d_model(world, far, **settings))
    scene = MjxScene(mj, spec.voxel, n, k)
    return MjxSearch3D(abstract, scene, int(substeps), _far_metres(float(abstract.far), spec.voxel))
