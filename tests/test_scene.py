"""The scene a viewer draws (``world.scene``), decoded with its own protobuf schema: every robot
with its trail of the last TRAIL_TICKS positions, grey without a current pose, and the task's
fixed marks (goals, search points) each tick."""

from __future__ import annotations

import numpy as np
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

from lcv import tasks
from lcv.world.scene import TRAIL_TICKS, SceneBuilder, scene_schema


def scene_class():
    name, encoding, data = scene_schema()
    assert encoding == "protobuf"
    pool = descriptor_pool.DescriptorPool()
    for f in descriptor_pb2.FileDescriptorSet.FromString(data).file:
        pool.Add(f)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(name))


def test_a_scene_draws_each_robot_its_trail_and_the_tasks_fixed_marks():
    Scene = scene_class()
    for name in ("pattern", "foraging", "antipodal"):
        task = tasks.get(name)
        ids = [f"r{i}" for i in range(task.n_robots)]
        builder = SceneBuilder(task, ids)
        rng = np.random.default_rng(5)
        path = [rng.normal(0, 10, (task.n_robots, 2)) for _ in range(TRAIL_TICKS + 7)]
        fresh = np.ones(task.n_robots, bool)
        fresh[1] = False
        for k, pos in enumerate(path):
            yaw = rng.uniform(-3, 3, task.n_robots)
            scene = Scene.FromString(
                builder.update(0.1 * k, pos, yaw, None, estop=k == len(path) - 1, fresh=fresh).encode()
            )
        entities = {e.id: e for e in scene.entities}
        for i, rid in enumerate(ids):
            robot = entities[f"robot/{rid}"]
            body, reach = robot.cylinders
            assert (body.pose.position.x, body.pose.position.y) == tuple(path[-1][i])
            assert reach.size.x == 2 * task.sensing.range_m
            trail = [(p.x, p.y) for p in robot.lines[0].points]
            assert trail == [tuple(p[i]) for p in path[-TRAIL_TICKS:]]  # the last TRAIL_TICKS, oldest first
            q = robot.arrows[0].pose.orientation
            assert np.isclose(2 * np.arctan2(q.z, q.w), yaw[i])
            assert robot.texts[0].text == rid
        grey = entities["robot/r1"].cylinders[0].color
        assert (grey.r, grey.g, grey.b) == (0.6, 0.6, 0.6)
        assert entities["robot/r0"].cylinders[0].color.r != 0.6
        if task.goals is not None:
            assert [(c.pose.position.x, c.pose.position.y) for c in entities["goals"].cubes] == [
                tuple(map(float, g)) for g in task.goals
            ]
        points = getattr(task.environment, "points", None)
        assert (points is not None) == ("search_points" in entities)
        if points is not None:
            assert len(entities["search_points"].spheres) == len(np.asarray(points))
        assert entities["status"].texts[0].text.startswith("E-STOP ENGAGED")
