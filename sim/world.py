"""Assembly of the MJCF world of an episode from a scenario (dm_control.mjcf on top of ``models/scene.xml``).

The robot and scene files stay as written (Menagerie layout); this module only adds what a scenario
describes: arena walls, static obstacles, moving obstacles (mocap bodies) and the rangefinder ring for the
scenario's ray count. Every element it adds is named.
"""

from __future__ import annotations

import math
from pathlib import Path

from dm_control import mjcf

from planning.geometry import StaticBox, StaticCircle, StaticMap
from sim.scenario import Scenario

MODELS_DIR = Path(__file__).resolve().parents[1] / "models"
SCENE_XML = MODELS_DIR / "scene.xml"

WALL_THICKNESS_M = 0.1  # half thickness of the arena walls [m]
WALL_HALF_HEIGHT_M = 0.5  # [m]
OBSTACLE_HALF_HEIGHT_M = 0.6  # moving obstacles are 1.2 m tall cylinders [m]
STATIC_HALF_HEIGHT_M = 0.5  # [m]
PARKED_Z_M = 0.0  # mocap bodies sit on the floor; their geom is offset by its half height [m]


def ray_site_name(index: int) -> str:
    """Name of the rangefinder site of ray ``index``."""
    return f"ray_{index:03d}"


def ray_sensor_name(index: int) -> str:
    """Name of the rangefinder sensor of ray ``index``."""
    return f"range_{index:03d}"


def moving_body_name(name: str) -> str:
    """Name of the mocap body of the moving obstacle called ``name`` in the scenario."""
    return f"moving_{name}"


def ray_angles_body(num_rays: int) -> list[float]:
    """Body-frame direction of every ray [rad]: evenly over 360 degrees, ray 0 along the heading (+x)."""
    return [2.0 * math.pi * i / num_rays for i in range(num_rays)]


def _replace_rangefinder_ring(root: mjcf.RootElement, num_rays: int) -> None:
    """Remove the ring shipped in robot.xml and add ``num_rays`` sites and rangefinders in its place."""
    ring = root.find("body", "rangefinder_ring")
    for site in list(ring.find_all("site", immediate_children_only=True)):
        site.remove()
    for sensor in list(root.sensor.rangefinder):
        sensor.remove()
    for i, a in enumerate(ray_angles_body(num_rays)):
        ring.add("site", name=ray_site_name(i), dclass="rangefinder", zaxis=[math.cos(a), math.sin(a), 0.0])
        root.sensor.add("rangefinder", name=ray_sensor_name(i), site=ray_site_name(i))


def _add_walls(root: mjcf.RootElement, s: Scenario) -> None:
    a = s.arena
    cx, cy = (a.x_min + a.x_max) / 2, (a.y_min + a.y_max) / 2
    hx, hy = (a.x_max - a.x_min) / 2, (a.y_max - a.y_min) / 2
    t, h = WALL_THICKNESS_M, WALL_HALF_HEIGHT_M
    walls = {
        "wall_south": ([cx, a.y_min - t, h], [hx + 2 * t, t, h]),
        "wall_north": ([cx, a.y_max + t, h], [hx + 2 * t, t, h]),
        "wall_west": ([a.x_min - t, cy, h], [t, hy, h]),
        "wall_east": ([a.x_max + t, cy, h], [t, hy, h]),
    }
    for name, (pos, size) in walls.items():
        root.worldbody.add("geom", name=name, dclass="wall", pos=pos, size=size)


def _add_static(root: mjcf.RootElement, s: Scenario) -> None:
    h = STATIC_HALF_HEIGHT_M
    for o in s.static_obstacles:
        pos = [o.center[0], o.center[1], h]
        if o.shape == "box":
            root.worldbody.add(
                "geom",
                name=f"static_{o.name}",
                dclass="static_box",
                pos=pos,
                size=[o.size[0], o.size[1], h],
                euler=[0.0, 0.0, o.yaw_rad],
            )
        else:
            root.worldbody.add("geom", name=f"static_{o.name}", dclass="static_cylinder", pos=pos, size=[o.radius_m, h])


def _add_moving(root: mjcf.RootElement, s: Scenario) -> None:
    for o in s.moving_obstacles:
        body = root.worldbody.add("body", name=moving_body_name(o.name), mocap=True, pos=[0.0, 0.0, PARKED_Z_M])
        body.add(
            "geom",
            name=f"{moving_body_name(o.name)}_geom",
            dclass="moving_obstacle",
            size=[o.radius_m, OBSTACLE_HALF_HEIGHT_M],
            pos=[0.0, 0.0, OBSTACLE_HALF_HEIGHT_M],
        )


def build_mjcf(scenario: Scenario) -> mjcf.RootElement:
    """Return the MJCF model of ``scenario``: scene + robot + walls + static and moving obstacles."""
    root = mjcf.from_path(str(SCENE_XML))
    root.model = f"sdaenav_{scenario.name}"
    root.option.timestep = scenario.physics_timestep_s
    _replace_rangefinder_ring(root, scenario.sensor.num_rays)
    if scenario.arena.walls:
        _add_walls(root, scenario)
    _add_static(root, scenario)
    _add_moving(root, scenario)
    return root


def static_map(scenario: Scenario) -> StaticMap:
    """The scenario's known static geometry: walls (when ``arena.walls``) and its static obstacles."""
    a = scenario.arena
    bounds = (a.x_min, a.x_max, a.y_min, a.y_max) if a.walls else None
    return StaticMap(bounds, *static_shapes(scenario))


def static_shapes(scenario: Scenario) -> tuple[tuple[StaticCircle, ...], tuple[StaticBox, ...]]:
    """The scenario's static cylinders and boxes as planning shapes."""
    obstacles = scenario.static_obstacles
    circles = tuple(StaticCircle(o.center, o.radius_m) for o in obstacles if o.shape == "cylinder")
    boxes = tuple(StaticBox(o.center, o.size, o.yaw_rad) for o in obstacles if o.shape == "box")
    return circles, boxes
