"""3D multi-object search with a frustum camera, after Zheng et al. (IROS 2021);
see ``docs/search3d.md``."""
from pomdpjax.envs.search3d.camera import DIRECTIONS, in_frustum, occluded, visible, voxel_coords, voxel_index
from pomdpjax.envs.search3d.model import (ACTIONS, DETECT, LOOKS, MOVES, NULL, NUM_ACTIONS,
                                          Search3DObject, Search3DObjectObs, Search3DPOMDP,
                                          Search3DRobot, agent, environment, make_search3d,
                                          search3d_model, true_state)
from pomdpjax.envs.search3d.world import IROS_FAR, Search3DWorld, default_far, random_world

__all__ = ["DIRECTIONS", "in_frustum", "occluded", "visible", "voxel_coords", "voxel_index",
           "ACTIONS", "DETECT", "LOOKS", "MOVES", "NULL", "NUM_ACTIONS", "Search3DObject",
           "Search3DObjectObs", "Search3DPOMDP", "Search3DRobot", "agent", "environment",
           "make_search3d", "search3d_model", "true_state", "IROS_FAR", "Search3DWorld",
           "default_far", "random_world"]
