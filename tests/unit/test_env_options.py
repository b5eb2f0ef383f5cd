"""``EnvOptions``: the one typed form of a keystep env's options, strict and round-tripping through JSON."""

import json

import pytest

from sugar_envs.observation import ObservationConfig
from sugar_envs.options import EnvOptions


def test_options_round_trip_through_json():
    options = EnvOptions(variation=None, observation=ObservationConfig(num_points=1024, keep_table=True,
                                                                       workspace_low=(-0.5, -0.5, 0.0)),
                         robot_mesh="full", max_retries=3, retry_tolerance=0.02, render_backend="cpu")
    text = json.dumps(options.to_dict())
    assert EnvOptions.from_dict(json.loads(text)) == options
    assert EnvOptions.from_dict({}) == EnvOptions()


def test_unknown_keys_and_bad_values_are_errors_that_name_them():
    with pytest.raises(ValueError, match=r"unknown env option\(s\) \['robot'\]"):
        EnvOptions.from_dict({"robot": "full"})
    with pytest.raises(ValueError, match="unknown observation option"):
        EnvOptions.from_dict({"observation": {"points": 10}})
    for bad, message in [({"robot_mesh": "mid"}, "robot_mesh"), ({"max_retries": 0}, "max_retries"),
                         ({"retry_tolerance": 0.0}, "retry_tolerance"), ({"variation": -1}, "variation"),
                         ({"observation": {"num_points": 0}}, "num_points")]:
        with pytest.raises(ValueError, match=message):
            EnvOptions.from_dict(bad)


def test_replace_changes_one_field_and_merges_observation_fields():
    options = EnvOptions(observation=ObservationConfig(num_points=2048))
    changed = options.replace(robot_mesh="full", observation={"image_size": 64})
    assert changed.robot_mesh == "full" and changed.observation == ObservationConfig(num_points=2048, image_size=64)
    assert options.robot_mesh == "lowpoly"  # frozen: the original is unchanged


@pytest.mark.parametrize("bad, message", [
    ({"observation": {"voxel_size": "a"}}, "voxel_size must be a number"),
    ({"observation": {"num_points": True}}, "num_points must be a positive int"),
    ({"observation": {"workspace_low": [0, "x", 0]}}, "three numbers"),
    ({"observation": {"keep_table": "yes"}}, "keep_table"),
    ({"observation": {"robot_points": "hand"}}, "robot_points must be one of"),
    ({"observation": [1, 2]}, "observation must be an ObservationConfig"),
    ({"variation": True}, "variation must be None or an int"),
    ({"max_retries": 2.5}, "max_retries"),
])
def test_wrong_types_are_value_errors_that_name_the_option(bad, message):
    with pytest.raises(ValueError, match=message):
        EnvOptions.from_dict(bad)
