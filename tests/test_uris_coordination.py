"""Target following's both-DOF options: a joint reward (`[task.dofs.D] joint_reward`) and the
surge stop while the target is off to the side (`[task.lost] off_centre`)."""

from __future__ import annotations

from schemas import DofMeasurement, SensorReading
from sonqld.behaviours.uris import TargetFollowing, TargetFollowingSettings


def reading(x: float, yaw: float, visible: bool = True) -> SensorReading:
    return SensorReading(
        seq=0,
        stamp=0.0,
        target_visible=visible,
        dofs={
            "x": DofMeasurement(position=x, velocity=0.0),
            "yaw": DofMeasurement(position=yaw, velocity=0.0),
        },
        vehicle_velocity={"x": 0.0, "yaw": 0.0},
        applied_setpoints={"x": 0.0, "yaw": 0.0},
    )


def behaviour(task: dict) -> TargetFollowing:
    return TargetFollowing(
        "uris1", "target_following", TargetFollowingSettings.model_validate(task)
    )


def test_joint_reward_is_the_lower_of_the_two() -> None:
    b = behaviour({"dofs": {"x": {"joint_reward": True}}})
    sensed = b.sense(reading(0.0, 0.7), ["x", "yaw"])  # x centred, yaw failing
    assert sensed["x"].reward == -1.0 and sensed["yaw"].reward == -1.0
    sensed = b.sense(reading(0.4, 0.0), ["x", "yaw"])  # yaw centred: x keeps its own 0
    assert sensed["x"].reward == 0.0 and sensed["yaw"].reward == 1.0
    plain = behaviour({}).sense(reading(0.0, 0.7), ["x", "yaw"])
    assert plain["x"].reward == 1.0  # off: the paper's own reward


def test_off_centre_stops_the_surge_only_beyond_the_edge() -> None:
    b = behaviour({"lost": {"off_centre": 0.6}})
    for yaw, stopped in ((0.59, False), (0.6, True), (-0.8, True)):
        b.sense(reading(0.5, yaw), ["x", "yaw"])
        setpoints = {"x": 0.3, "yaw": 0.2}
        why = b.guard(setpoints)
        assert (setpoints["x"] == 0.0) is stopped and ("x" in why) is stopped
        assert setpoints["yaw"] == 0.2
    off = behaviour({})
    off.sense(reading(0.5, 0.9), ["x", "yaw"])
    setpoints = {"x": 0.3, "yaw": 0.2}
    assert off.guard(setpoints) == {} and setpoints["x"] == 0.3
