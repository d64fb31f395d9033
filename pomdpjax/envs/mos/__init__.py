"""pomdp-py's 2D multi-object search (MOS) domain (see ``docs/mos.md``)."""
from pomdpjax.envs.mos.model import (ACTIONS, EAST, FIND, LOOK, NORTH, NULL, SOUTH, WEST,
                                     MosObject, MosObjectObs, MosPOMDP, MosRobot, make_mos,
                                     make_random_mos, true_state,
                                     environment, agent)
from pomdpjax.envs.mos.sensors import (DEFAULT_SENSOR, Fan, SensorConfig, build_fan,
                                       cells_in_view, laser_sensor, parse_sensor,
                                       proximity_sensor, view_mask)
from pomdpjax.envs.mos.world import (EXAMPLE_WORLDS, World, parse_world, random_world,
                                     world_from_name, world_text)

__all__ = ["ACTIONS", "EAST", "FIND", "LOOK", "NORTH", "NULL", "SOUTH", "WEST", "MosObject",
           "MosObjectObs", "MosPOMDP", "MosRobot", "make_mos", "make_random_mos", "true_state", "environment", "agent",
           "DEFAULT_SENSOR", "Fan", "SensorConfig", "build_fan", "cells_in_view", "laser_sensor",
           "parse_sensor", "proximity_sensor", "view_mask", "EXAMPLE_WORLDS", "World",
           "parse_world", "random_world", "world_from_name", "world_text"]
from pomdpjax.envs.mos.baselines import greedy_policy, random_legal_policy  # noqa: E402
from pomdpjax.envs.mos.render import animate_episode, draw_episode, draw_world, replay  # noqa: E402

__all__ += ["greedy_policy", "random_legal_policy", "animate_episode", "draw_episode",
            "draw_world", "replay"]
