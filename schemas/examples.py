"""One valid, realistic instance of every message: for tests, docs and tools on either side."""

import numpy as np

from schemas.messages import (
    Action,
    AdminReply,
    AdminRequest,
    DofMeasurement,
    GroundTruth,
    LearnerStats,
    LearningSample,
    Mode,
    Observation,
    Pose2D,
    SensorReading,
    StreamSpec,
    TargetPosition,
    Telemetry,
    VelocityCommand,
    Weights,
    WireMessage,
)


def examples() -> list[WireMessage]:
    """A fresh list, one message per type in schemas.MESSAGES order."""
    rng = np.random.default_rng(7)
    return [
        SensorReading(
            seq=41,
            stamp=12.3,
            target_visible=True,
            dofs={
                "x": DofMeasurement(position=0.25, velocity=-0.1),
                "yaw": DofMeasurement(position=-0.5, velocity=0.05),
            },
            vehicle_velocity={"x": 0.12, "yaw": -0.03},
            applied_setpoints={"x": 0.15, "yaw": -0.05},
            pose=Pose2D(x=0.4, y=-1.1, yaw=1.57),
        ),
        VelocityCommand(
            seq=41, stamp=12.3, setpoints={"x": 0.15, "yaw": -0.05}, ttl=0.9, source="sonqld"
        ),
        GroundTruth(
            stamp=12.3,
            vehicle=Pose2D(x=0.4, y=-1.1, yaw=1.57),
            vehicle_velocity={"x": 0.12, "yaw": -0.03},
            target=TargetPosition(x=1.0, y=0.5),
            tank_radius=2.25,
            camera_fov=1.05,
        ),
        LearningSample(
            seq=40,
            stamp=12.3,
            state=[-0.5, 0.05],
            action=-0.05,
            reward=0.0,
            next_state=[-0.45, 0.1],
        ),
        Weights.from_arrays(
            [
                (rng.standard_normal((6, 3)), rng.standard_normal(6)),
                (rng.standard_normal((1, 6)), rng.standard_normal(1)),
            ],
            version=17,
            stamp=12.0,
            samples_seen=40,
            db_size=33,
        ),
        Telemetry(
            tick=41,
            stamp=12.3,
            state=[-0.5, 0.05],
            proposed_action=-0.1,
            executed_action=-0.05,
            reward=0.0,
            avg_reward_20=-0.35,
            epsilon=0.3,
            weights_version=17,
            lateness=0.0004,
            mode=Mode.LEARNING,
            reason="weights fresh, sensor fresh",
            rejections={"uris/r1/sensors:non_finite": 2},
            learner_alive=True,
        ),
        LearnerStats(
            stamp=12.0,
            td_loss=0.012,
            sweeps_per_s=950.0,
            db_size=33,
            samples_received=40,
            samples_missed=1,
            weights_version=17,
            iterations=12000,
        ),
        AdminRequest(command="epsilon", value=0.1),
        AdminReply(
            ok=True, message="epsilon set", status={"epsilon": 0.1, "mode": "learning", "tick": 41}
        ),
        StreamSpec(
            kind="target_following",
            sample_time=0.3,
            state_names=["image_position", "image_velocity"],
            action_unit="rad/s",
            sonql={
                "state_low": [-1.0, -1.0],
                "state_high": [1.0, 1.0],
                "action_low": -0.5,
                "action_high": 0.5,
                "n_actions": 21,
                "reward_low": -1.0,
                "reward_high": 1.0,
                "hidden": [6],
                "gamma": 0.9,
                "epsilon": 0.3,
                "density": 0.4,
                "update": "sequential",
                "learning_rate": 0.1,
                "td_clip": None,
            },
        ),
        Observation(
            seq=200,
            stamp=20.0,
            states={"force": [-0.52, 0.013]},
            rewards={"force": -1.0},
            terminal=False,
            end_states={"force": [-0.31, 0.021]},
            applied={"force": 1.0},
        ),
        Action(seq=200, stamp=20.0, actions={"force": -1.0}, ttl=0.25),
    ]
