"""The law, the controller format and its errors."""

from __future__ import annotations

import numpy as np
import pytest

from lcv import tasks
from lcv.config import controller_from_dict, dumps_controller, dumps_P, load_controller, parse_toml
from lcv.controller import Controller, ScalarSpec, VectorSpec
from lcv.errors import ConfigError, UnknownNameError
from lcv.law import limit_speed, velocity
from lcv.measures import LocalView, Sensing, perp, unit


def test_unit_of_zero_is_zero_and_perp_turns_clockwise():
    assert np.array_equal(unit(np.zeros(2)), np.zeros(2))
    assert np.allclose(unit(np.array([3.0, 4.0])), [0.6, 0.8])
    assert np.array_equal(perp(np.array([1.0, 2.0])), [2.0, -1.0])


def test_speed_rules():
    v = np.array([[3.0, 4.0], [0.3, 0.4], [0.0, 0.0]])
    assert np.allclose(limit_speed(v, "clip", 1.0), [[0.6, 0.8], [0.3, 0.4], [0, 0]])
    assert np.allclose(limit_speed(v, "renormalise", 2.0), [[1.2, 1.6], [1.2, 1.6], [0, 0]])


def _view(pos, others, rng=16.0, goal=(10.0, 0.0)):
    others = np.asarray(others, dtype=float).reshape(-1, 2)
    return LocalView(
        pos=np.asarray(pos, float),
        vel=np.zeros(2),
        group=np.asarray(0),
        nb_pos=others,
        nb_vel=np.zeros_like(others),
        nb_group=np.zeros(len(others), int),
        nb_valid=np.ones(len(others), bool),
        sensing=Sensing(range_m=rng),
        goal=np.asarray(goal, float),
    )


def test_worked_example_is_linear_combination():
    """The paper's worked example: v = (p11 S_n + p12 S_g) V_n + (p21 S_n + p22 S_g) V_g."""
    c = Controller(
        scalars=(ScalarSpec("s_n", ("nn_distance",)), ScalarSpec("s_g", ("goal_distance",))),
        vectors=(VectorSpec("v_n", "nn_unit"), VectorSpec("v_g", "goal_unit")),
        P=np.array([[0.1, 0.2], [0.3, 0.4]]),
        max_speed_mps=100.0,
    )
    v = velocity(c, _view([0, 0], [[0, 2]]))
    s_n, s_g = 2.0, 10.0
    expected = (0.1 * s_n + 0.2 * s_g) * np.array([0, 1]) + (0.3 * s_n + 0.4 * s_g) * np.array([1, 0])
    assert np.allclose(v, expected)


def test_antipodal_preset_matches_the_authors_matrix():
    c = tasks.get("antipodal").preset
    assert c.shape == (4, 3) and c.gain == 10.0 and c.speed_rule == "clip"
    assert np.array_equal(c.P, [[-0.01, 0, 0.8], [0, 0.05, 0], [0, -0.1, -0.1], [0, 0.1, 0]])


def test_cohesion_preset_has_the_row_the_paper_dropped():
    c = tasks.get("cohesion").preset
    assert c.shape == (6, 6)
    assert np.array_equal(c.P[3], [-0.1, 0.1, 0, 0, 0, 1.2])
    # the paper prints 3 x P with the 10/d^3 gain folded in for the other rows
    assert np.allclose(
        3 * c.P_array[[0, 1, 2, 4, 5]][:, [0, 1, 4, 5]],
        [[-0.3, -0.3, 0, 5.4], [0.3, 0, 0, -2.4], [0, -0.3, 0, 0.9], [0, 0, 0, 1.2], [0, 0, 0.03, 0.03]],
    )


@pytest.mark.parametrize("task", tasks.names())
def test_controller_toml_round_trip_is_lossless(task, tmp_path):
    c = tasks.get(task).preset
    f = tmp_path / "c.toml"
    f.write_text(dumps_controller(c, meta={"cost": 1.5, "seed": 3}))
    again = load_controller(f)
    assert again == c
    one_line = tmp_path / "p.toml"
    one_line.write_text(dumps_P(c.P))
    assert load_controller(one_line, base=c) == c


def test_params_by_named_rows_and_columns():
    base = tasks.get("antipodal").preset
    c = controller_from_dict(parse_toml("[P]\nto_goal = { bias = 1.0 }\n", "x"), base)
    expected = np.zeros((4, 3))
    expected[0, 2] = 1.0
    assert np.array_equal(c.P, expected)


@pytest.mark.parametrize(
    "text, fragment",
    [
        ("P = [[1, 2], [3, 4]]", "has shape 2x2, expected 4 x 3"),
        ("P = [[1, 2, 3], [4, 5, 6], [7, 8, 9], [1, 2, nan]]", "P[3][2]: nan is not a finite number"),
        ('P = [[1, 2, 3], [4, 5, 6], [7, 8, 9], [1, 2, "x"]]', "must be a 4 x 3 matrix"),
        ("gian = 3.0", "unknown key 'gian' (did you mean 'gain'?)"),
        ("[P]\nto_gaol = { bias = 1 }", "unknown row (vector) 'to_gaol' (did you mean 'to_goal'?)"),
        ("[P]\nto_goal = { bais = 1 }", "unknown column (scalar) 'bais' (did you mean 'bias'?)"),
        ('speed_rule = "clamp"', "unknown speed_rule 'clamp'"),
        ('scalars = [{ name = "a", of = "nn_distanse" }]\nP = [[1]]', "did you mean 'nn_distance'?"),
        ('scalars = [{ name = "a", of = "one" }]', "give 'P' too"),
        ("P = [[1, 2, 3]", "invalid TOML"),
        ("max_speed_mps = -1.0", "max_speed_mps > 0"),
    ],
)
def test_bad_params_name_the_problem(text, fragment):
    base = tasks.get("antipodal").preset
    with pytest.raises(ConfigError) as e:
        controller_from_dict(parse_toml(text, "params.toml"), base, where="params.toml")
    assert fragment in str(e.value)
    assert "params.toml" in str(e.value)


def test_unknown_measurement_is_an_unknown_name_error():
    with pytest.raises(UnknownNameError, match="did you mean 'goal_unit'"):
        Controller(scalars=(ScalarSpec("b", ("one",)),), vectors=(VectorSpec("g", "goal_unti"),), P=np.ones((1, 1)))


def test_missing_file_is_a_config_error(tmp_path):
    with pytest.raises(ConfigError, match="cannot read"):
        load_controller(tmp_path / "nope.toml")
