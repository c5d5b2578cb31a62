"""What a viewer draws of a swarm: one Foxglove ``SceneUpdate`` per tick (robots as discs with a
heading arrow, their sensing discs, trails, goals, search points, the e-stop), built the same way
for the live view (``lcv view``) and for recordings (the ``/lcv/scene`` channel), so Foxglove shows
a running swarm and a recorded one alike. The frame is the task's, ``task``; metres.
"""

from __future__ import annotations

import functools
import math
from collections import deque

import numpy as np

FRAME = "task"
SCENE_TOPIC = "/lcv/scene"
TRAIL_TICKS = 50


@functools.cache
def _fx():
    """foxglove.messages, imported once (quietly: it warns about its own deprecations)."""
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        import foxglove.messages as m
    return m


def pose_msg(x: float, y: float, yaw: float = 0.0, z: float = 0.0):
    """A Foxglove Pose at (x, y, z) [m] with heading yaw [rad] about z."""
    m = _fx()
    level = yaw == 0.0 and math.copysign(1.0, yaw) > 0  # -0.0 turns z to -0.0, which protobuf keeps
    return m.Pose(
        position=m.Vector3(x=float(x), y=float(y), z=z),
        orientation=_level() if level else m.Quaternion(x=0.0, y=0.0, z=math.sin(yaw / 2), w=math.cos(yaw / 2)),
    )


@functools.cache
def _level():
    """The orientation of heading 0: most poses of a scene have it."""
    return _fx().Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)


def timestamp(t_s: float):
    """A Foxglove Timestamp of t_s [s]."""
    return _fx().Timestamp(int(t_s), int((t_s % 1) * 1e9))


def _color(i: int, n: int, alpha: float = 1.0):
    """The robot colours of the pictures (viridis), so a recording looks like its picture."""
    from matplotlib import colormaps

    r, g, b, _ = colormaps["viridis"](i / max(1, n - 1))
    return _fx().Color(r=float(r), g=float(g), b=float(b), a=alpha)


class SceneBuilder:
    """Turns ticks of one task into SceneUpdates; keeps each robot's trail. What does not change
    from tick to tick (sizes, colours, goals, search points) is built once, and each trail point
    once, when the robot passes it: a tick of 100 robots builds some 1500 objects, not 9000."""

    def __init__(self, task, ids):
        m = _fx()
        self.task, self.ids = task, tuple(ids)
        self.radius = r = task.robot_radius_m or 0.02 * task.arena_m
        R = task.sensing.range_m
        self.trails: list[deque] = [deque(maxlen=TRAIL_TICKS) for _ in self.ids]  # of Point3
        self._colors = [(_color(i, len(self.ids)), _color(i, len(self.ids), 0.08)) for i in range(len(self.ids))]
        self._grey = m.Color(r=0.6, g=0.6, b=0.6, a=1.0)
        self._origin = pose_msg(0, 0)
        self._body = m.Vector3(x=2 * r, y=2 * r, z=0.02)
        self._range = m.Vector3(x=2 * R, y=2 * R, z=0.001)
        tol = task.goal_tolerance_m or r
        self._goals = (
            None
            if task.goals is None
            else [
                m.CubePrimitive(
                    pose=pose_msg(g[0], g[1]), size=m.Vector3(x=2 * tol, y=2 * tol, z=0.005), color=self._colors[i][1]
                )
                for i, g in enumerate(task.goals)
            ]
        )
        points = getattr(task.environment, "points", None)
        self._points = (
            None
            if points is None
            else [
                m.SpherePrimitive(
                    pose=pose_msg(p[0], p[1]),
                    size=m.Vector3(x=0.5 * r, y=0.5 * r, z=0.5 * r),
                    color=m.Color(r=0.9, g=0.4, b=0.1, a=0.8),
                )
                for p in np.asarray(points)
            ]
        )

    def update(
        self,
        t_s: float,
        pos: np.ndarray,
        yaw: np.ndarray | None = None,
        env: dict | None = None,
        estop: bool = False,
        fresh: np.ndarray | None = None,
    ):
        """The scene at run time t_s [s]: pos (N, 2) [m], yaw (N,) [rad]; env: the task's
        environment arrays; fresh (N,) False: a robot without a current pose (drawn grey)."""
        m = _fx()
        stamp = timestamp(t_s)
        yaws = [0.0] * len(self.ids) if yaw is None else [float(v) for v in yaw]
        r = self.radius
        entities = []
        for i, rid in enumerate(self.ids):
            x, y = float(pos[i][0]), float(pos[i][1])
            trail = self.trails[i]
            trail.append(m.Point3(x=x, y=y, z=0.0))
            solid, faint = self._colors[i]
            if fresh is not None and not fresh[i]:
                solid = self._grey
            entities.append(
                m.SceneEntity(
                    timestamp=stamp,
                    frame_id=FRAME,
                    id=f"robot/{rid}",
                    cylinders=[
                        m.CylinderPrimitive(
                            pose=pose_msg(x, y, z=0.01), size=self._body, bottom_scale=1.0, top_scale=1.0, color=solid
                        ),
                        m.CylinderPrimitive(
                            pose=pose_msg(x, y), size=self._range, bottom_scale=1.0, top_scale=1.0, color=faint
                        ),
                    ],
                    arrows=[
                        m.ArrowPrimitive(
                            pose=pose_msg(x, y, yaws[i], 0.03),
                            shaft_length=1.5 * r,
                            shaft_diameter=0.3 * r,
                            head_length=0.6 * r,
                            head_diameter=0.6 * r,
                            color=solid,
                        )
                    ],
                    lines=[
                        m.LinePrimitive(
                            type=m.LinePrimitiveLineType.LineStrip,
                            pose=self._origin,
                            thickness=2.0,
                            scale_invariant=True,
                            color=solid,
                            points=list(trail),
                        )
                    ],
                    texts=[
                        m.TextPrimitive(
                            pose=pose_msg(x, y + 1.5 * r, z=0.05),
                            billboard=True,
                            font_size=12.0,
                            scale_invariant=True,
                            color=solid,
                            text=rid,
                        )
                    ],
                )
            )
        if self._goals is not None:
            entities.append(m.SceneEntity(timestamp=stamp, frame_id=FRAME, id="goals", cubes=self._goals))
        if self._points is not None:
            entities.append(m.SceneEntity(timestamp=stamp, frame_id=FRAME, id="search_points", spheres=self._points))
        a = self.task.arena_m
        entities.append(
            m.SceneEntity(
                timestamp=stamp,
                frame_id=FRAME,
                id="status",
                texts=[
                    m.TextPrimitive(
                        pose=pose_msg(-a, a, z=0.1),
                        billboard=True,
                        font_size=16.0,
                        scale_invariant=True,
                        color=m.Color(r=0.9, g=0.1, b=0.1, a=1.0) if estop else m.Color(r=0.2, g=0.2, b=0.2, a=1),
                        text=("E-STOP ENGAGED  " if estop else "") + f"{self.task.id}  t = {t_s:.1f} s",
                    )
                ],
            )
        )
        return m.SceneUpdate(entities=entities)


def scene_schema() -> tuple[str, str, bytes]:
    """(name, encoding, data) of the SceneUpdate schema, for an MCAP writer."""
    s = _fx().SceneUpdate.get_schema()
    return s.name, s.encoding, bytes(s.data)
