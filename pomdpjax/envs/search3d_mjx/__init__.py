"""3D object search executed through MuJoCo MJX physics (the ``mjx`` extra); see
``docs/search3d_mjx.md``. Importing this package does not import mujoco: the
functions that need it import it when called."""
from pomdpjax.envs.search3d_mjx.env import (PAN_TILT, MjxRobot, MjxScene, MjxSearch3D, agent,
                                            check_mjcf, joint_targets, make_search3d_mjx,
                                            obstacle_voxels, scene_view_blocked)
from pomdpjax.envs.search3d_mjx.physics import (FOV_DEG, NEAR, RAY_GROUPS, camera_pose, execute,
                                                in_frustum, refresh, visible)
from pomdpjax.envs.search3d_mjx.scene import (CAMERA, JOINTS, ROBOT_GROUP, Box, SceneSpec,
                                              build_model, check_spec, large_scene, scene_xml,
                                              small_scene)

__all__ = ["PAN_TILT", "MjxRobot", "MjxScene", "MjxSearch3D", "agent", "check_mjcf",
           "joint_targets", "make_search3d_mjx", "obstacle_voxels", "scene_view_blocked",
           "FOV_DEG", "NEAR", "RAY_GROUPS", "camera_pose", "execute", "in_frustum", "refresh",
           "visible", "CAMERA", "JOINTS", "ROBOT_GROUP", "Box", "SceneSpec", "build_model",
           "check_spec", "large_scene", "scene_xml", "small_scene"]
