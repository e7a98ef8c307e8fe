"""The arm in 3D as Foxglove's scene (foxglove.SceneUpdate, in metres, frame `base`, which
`BASE` places in `world`: foxglove.FrameTransform on `tf`), for the Foxglove bridge's live
channels and the recordings' (docs/protocol.md, Recordings):
the backbone and the targets of `sim/truth` (on hardware the arm model's backbone at the
motors' pulls), and the sensors' rays out to their range, from the model's sensor poses
and `sensor/proximity`."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from foxglove.messages import (
    Color,
    FrameTransform,
    LinePrimitive,
    LinePrimitiveLineType,
    Point3,
    Pose,
    Quaternion,
    SceneEntity,
    SceneUpdate,
    SpherePrimitive,
    Vector3,
)

from tendril import keys, kinematics
from tendril.config import Config
from tendril.messages import Message, MotorState, Proximity, SimTruth

TOPIC = "scene"
FRAME = "base"
TRANSFORMS = "tf"
BASE = FrameTransform(parent_frame_id="world", child_frame_id=FRAME,
                      translation=Vector3(x=0.0, y=0.0, z=0.0),
                      rotation=Quaternion(x=0.0, y=0.0, z=0.0, w=1.0))
"""The arm's base at the world's origin, its z up: the frame a 3D panel follows."""
SHAPED = (keys.SIM_TRUTH.expr, keys.MOTOR_STATE.expr, keys.SENSOR_PROXIMITY.expr)
"""The keys the scene is drawn from."""
M_PER_MM = 1e-3
ARM, MODEL, TARGET, RAY = (Color(r=1.0, g=0.55, b=0.1, a=1.0), Color(r=0.2, g=0.5, b=1.0, a=1.0),
                           Color(r=0.9, g=0.3, b=0.2, a=0.6), Color(r=0.2, g=0.8, b=0.3, a=1.0))


def points(mm: Any) -> list[Point3]:
    return [Point3(x=float(x), y=float(y), z=float(z)) for x, y, z in np.asarray(mm) * M_PER_MM]


def sphere(center_mm: Sequence[float], radius_mm: float) -> SpherePrimitive:
    d, c = 2 * radius_mm * M_PER_MM, np.asarray(center_mm) * M_PER_MM
    return SpherePrimitive(pose=Pose(position=Vector3(x=float(c[0]), y=float(c[1]),
                                                      z=float(c[2])),
                                     orientation=Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)),
                           size=Vector3(x=d, y=d, z=d), color=TARGET)


class Scene:
    """The newest truth, motors' state and reading, and the scene they draw."""

    def __init__(self, cfg: Config) -> None:
        self.cfg = cfg
        self.newest: dict[str, Any] = {}

    def take(self, key: str, msg: Message) -> bool:
        """Keep `msg` if the scene is drawn from `key`; whether a new scene is due: at a
        truth, or at a motors' state where no truth comes (hardware)."""
        if key not in SHAPED:
            return False
        self.newest[key] = msg
        return key == keys.SIM_TRUTH.expr or (key == keys.MOTOR_STATE.expr
                                             and keys.SIM_TRUTH.expr not in self.newest)

    def update(self) -> SceneUpdate | None:
        """The scene of what was taken; None before anything was."""
        truth: SimTruth | None = self.newest.get(keys.SIM_TRUTH.expr)
        state: MotorState | None = self.newest.get(keys.MOTOR_STATE.expr)
        reading: Proximity | None = self.newest.get(keys.SENSOR_PROXIMITY.expr)
        lines, spheres = [], []
        if truth is not None:
            lines.append(LinePrimitive(type=LinePrimitiveLineType.LineStrip, thickness=0.004,
                                       points=points(truth.backbone_mm), color=ARM))
            spheres += [sphere(t.center_mm, t.radius_mm) for t in truth.targets]
        if state is not None:
            model = kinematics.forward(state.pull_mm, self.cfg.robot, self.cfg.sensors)
            if truth is None:
                lines.append(LinePrimitive(type=LinePrimitiveLineType.LineStrip,
                                           thickness=0.004, points=points(model.backbone_mm),
                                           color=MODEL))
            if reading is not None:
                rays = [end for o, a, r in zip(model.sensor_origin_mm, model.sensor_axis,
                                               reading.range_mm, strict=True)
                        if r is not None for end in (o, o + a * r)]
                if rays:
                    lines.append(LinePrimitive(type=LinePrimitiveLineType.LineList,
                                               thickness=0.002, points=points(rays),
                                               color=RAY))
        if not (lines or spheres):
            return None
        return SceneUpdate(entities=[SceneEntity(frame_id=FRAME, id="arm", lines=lines,
                                                 spheres=spheres)])
