"""The one factory of the obstacle state and the avoidance from the configuration.

The daemon, the demo, the bench and the scenario harness all build the map and the avoidance here,
from `[camera]`, `[occupancy]` and `[avoidance]`, so a setting in the file is the setting flown
everywhere (before, every ObstacleMap outside the tests was built from code defaults).
"""

from __future__ import annotations

from dataclasses import replace

from companiond.config import Config
from occupancy.avoidance import Avoidance
from occupancy.map import ObstacleMap


def build_obstacle_map(config: Config) -> ObstacleMap:
    """The bin-occupancy filter over S for the configured camera, region and filter settings; the body
    whose footprint it marks free is the one the avoidance keeps clear ([avoidance] body_*), and what
    its erosion calls unknown and occupied is what the avoidance does ([avoidance] known_min, p_min)."""
    avoid = config.avoidance
    settings = replace(config.occupancy.to_settings(), body_radius_m=avoid.body_radius_m,
                       body_half_height_m=avoid.body_half_height_m, known_erosion_min_known=avoid.known_min,
                       known_erosion_p_occupied=avoid.p_min)
    return ObstacleMap(config.occupancy.to_region(), config.camera.to_camera(), settings)


def build_avoidance(config: Config) -> Avoidance:
    """A fresh obstacle map and the avoidance that reads it (`avoidance.map`)."""
    return Avoidance(build_obstacle_map(config), config.avoidance.to_settings())
