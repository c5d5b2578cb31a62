"""The measurement library: definitions, degenerate cases, batching."""

from __future__ import annotations

import numpy as np
import pytest

from lcv.measures import SCALARS, VECTORS, LocalView, Measurements, Sensing


def view(
    pos,
    others,
    groups=None,
    own_group=0,
    rng=10.0,
    vel=(0.0, 0.0),
    nb_vel=None,
    goal=(5.0, 0.0),
    points=None,
    counters=None,
    **sensing,
):
    others = np.asarray(others, dtype=float).reshape(-1, 2)
    K = len(others)
    return LocalView(
        pos=np.asarray(pos, float),
        vel=np.asarray(vel, float),
        group=np.asarray(own_group),
        nb_pos=others,
        nb_vel=np.zeros((K, 2)) if nb_vel is None else np.asarray(nb_vel, float),
        nb_group=np.zeros(K, int) if groups is None else np.asarray(groups),
        nb_valid=np.ones(K, bool),
        sensing=Sensing(range_m=rng, **sensing),
        goal=np.asarray(goal, float),
        points=None if points is None else np.asarray(points, float),
        counters=None if counters is None else np.asarray(counters, float),
    )


def S(name, v):
    return Measurements(v).scalar(name)


def V(name, v):
    return Measurements(v).vector(name)


ALL_POINTS = [[1.0, 0.0], [-1.0, 0.0]]


@pytest.mark.parametrize("case", ["none", "coincident", "on_range", "zero_weights"])
def test_every_measurement_is_finite_in_degenerate_cases(case):
    others = {"none": [], "coincident": [[1.0, 1.0]], "on_range": [[11.0, 1.0]], "zero_weights": [[2.0, 1.0]]}[case]
    counters = [0.0, 0.0] if case == "zero_weights" else [3.0, 3.0]
    v = view([1.0, 1.0], others, points=ALL_POINTS, counters=counters, goal=(1.0, 1.0))
    m = Measurements(v)
    for name in SCALARS:
        assert np.isfinite(m.scalar(name)).all(), name
    for name in VECTORS:
        assert np.isfinite(m.vector(name)).all(), name


def test_neighbours_are_strictly_within_range_and_default_distance_applies():
    v = view([0, 0], [[10.0, 0.0]], rng=10.0)
    assert S("neighbour_count", v) == 0
    assert S("nn_distance", v) == 10.0  # default: the sensing range
    assert np.array_equal(V("nn_unit", v), [0, 0])
    v = view([0, 0], [[9.99, 0.0]], rng=10.0, no_neighbour_distance_m=5000.0)
    assert S("neighbour_count", v) == 1 and S("nn_distance", v) == pytest.approx(9.99)
    assert S("nn_distance", view([0, 0], [], rng=10.0, no_neighbour_distance_m=5000.0)) == 5000.0


def test_nearest_tie_goes_to_the_first_candidate():
    v = view([0, 0], [[0.0, 3.0], [3.0, 0.0], [0.0, -3.0]])
    assert np.allclose(V("nn_unit", v), [0, 1])


def test_centroids_counts_and_groups():
    v = view([0, 0], [[2.0, 0.0], [0.0, 2.0], [-4.0, 0.0], [50.0, 0.0]], groups=[1, 1, 2, 2], own_group=1)
    assert S("same_group_count", v) == 2 and S("other_group_count", v) == 1
    assert np.allclose(V("same_centroid_unit", v), np.array([1, 1]) / np.sqrt(2))
    assert np.allclose(V("other_centroid_unit", v), [-1, 0])
    assert S("other_centroid_distance", v) == pytest.approx(4.0)
    # centroid of the sensed (2, 0), (0, 2), (-4, 0) is (-2/3, 2/3)
    assert np.allclose(V("centroid_unit", v), np.array([-1, 1]) / np.sqrt(2))
    lone = view([0, 0], [[2.0, 0.0]], groups=[1], own_group=1)
    assert S("other_centroid_distance", lone) == 1000.0
    assert np.array_equal(V("other_centroid_unit", lone), [0, 0])


def test_origin_goal_velocity_and_heading():
    v = view([3.0, 4.0], [[3.0, 5.0]], vel=(1.0, 0.0), nb_vel=[[0.0, 1.0]], goal=(3.0, 0.0))
    assert S("origin_distance", v) == 5.0 and S("goal_distance", v) == 4.0
    assert np.allclose(V("origin_unit", v), [-0.6, -0.8])
    assert np.allclose(V("goal_unit", v), [0, -1])
    assert np.array_equal(V("velocity", v), [1.0, 0.0])
    assert np.allclose(V("heading_unit", v), np.array([1, 1]) / np.sqrt(2))  # circular mean
    assert S("speed", v) == 1.0 and S("mean_neighbour_speed", v) == 1.0
    assert np.array_equal(V("origin_unit", view([0, 0], [])), [0, 0])


def test_radial_measures():
    # self at angle 0, radius 10; nearest neighbour at angle +90 deg, radius 8
    v = view([10.0, 0.0], [[0.0, 8.0]], rng=20.0)
    assert S("nn_origin_distance_gap", v) == pytest.approx(2.0)
    assert S("nn_bearing_gap", v) == pytest.approx(np.pi / 2)
    # wrap: self at 170 deg, neighbour at -170 deg -> +20 deg
    a, b = np.deg2rad(170), np.deg2rad(-170)
    v = view([10 * np.cos(a), 10 * np.sin(a)], [[10 * np.cos(b), 10 * np.sin(b)]], rng=20.0)
    assert S("nn_bearing_gap", v) == pytest.approx(np.deg2rad(20))
    alone = view([10.0, 0.0], [])
    assert S("nn_origin_distance_gap", alone) == 0 and S("nn_bearing_gap", alone) == 0


def test_search_point_measures():
    pts = [[1.0, 0.0], [0.0, 3.0], [50.0, 0.0]]
    v = view([0, 0], [], points=pts, counters=[10.0, 30.0, 200.0], rng=8.0)
    assert S("closest_point_counter", v) == 10.0  # the far point is not sensed
    assert np.allclose(V("closest_point_unit", v), [1, 0])
    # weighted sum of the vectors to sensed points: 10 * (1, 0) + 30 * (0, 3) = (10, 90)
    assert np.allclose(V("weighted_points_unit", v), np.array([10.0, 90.0]) / np.hypot(10.0, 90.0))
    none = view([0, 0], [], points=pts, counters=[1.0, 1.0, 1.0], rng=0.5)
    assert S("closest_point_counter", none) == 0
    assert np.array_equal(V("closest_point_unit", none), [0, 0])
    cancel = view([0, 0], [], points=[[1.0, 0.0], [-1.0, 0.0]], counters=[5.0, 5.0])
    assert np.array_equal(V("weighted_points_unit", cancel), [0, 0])


def test_batched_views_equal_single_views():
    rng = np.random.default_rng(4)
    L, K = 7, 5
    pos, nb = rng.uniform(-5, 5, (L, 2)), rng.uniform(-5, 5, (L, K, 2))
    vel, nbv = rng.normal(size=(L, 2)), rng.normal(size=(L, K, 2))
    groups, own = rng.integers(0, 3, (L, K)), rng.integers(0, 3, L)
    pts, cnt = rng.uniform(-5, 5, (4, 2)), rng.uniform(1, 200, (L, 4))
    batched = LocalView(
        pos=pos,
        vel=vel,
        group=own,
        nb_pos=nb,
        nb_vel=nbv,
        nb_group=groups,
        nb_valid=np.ones((L, K), bool),
        sensing=Sensing(6.0),
        goal=pos[::-1],
        points=pts,
        counters=cnt,
    )
    mb = Measurements(batched)
    for b in range(L):
        single = LocalView(
            pos=pos[b],
            vel=vel[b],
            group=own[b],
            nb_pos=nb[b],
            nb_vel=nbv[b],
            nb_group=groups[b],
            nb_valid=np.ones(K, bool),
            sensing=Sensing(6.0),
            goal=pos[::-1][b],
            points=pts,
            counters=cnt[b],
        )
        ms = Measurements(single)
        for name in SCALARS:
            assert np.allclose(
                mb.scalar(name)[b] if np.ndim(mb.scalar(name)) else mb.scalar(name),
                ms.scalar(name),
                rtol=1e-12,
                atol=1e-12,
            ), name
        for name in VECTORS:
            assert np.allclose(mb.vector(name)[b], ms.vector(name), rtol=1e-12, atol=1e-12), name
