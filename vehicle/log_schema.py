"""The car's log as other tools read it: a JSON Schema for each MCAP channel, and Foxglove's own messages.

Every channel of a `Recorder` log carries a schema (encoding `jsonschema`, messages `json`), so the `mcap`
CLI and library show what each message holds and Foxglove's Plot and Raw Messages panels list the fields:

| topic    | schema                 | written                                                           |
| -------- | ---------------------- | ----------------------------------------------------------------- |
| /config  | marlcc.Config          | once: the car's config and the policy's metadata                  |
| /tick    | marlcc.Tick            | every tick: inputs, belief, observation, actions, command, timing |
| /event   | marlcc.Event           | rare things (the stop)                                            |
| /pose    | foxglove.PoseInFrame   | every tick: the belief's pose in the track's world frame          |
| /track   | foxglove.SceneUpdate   | once: the track's walls and centre line (Foxglove's 3D panel)     |

The Foxglove schemas are the JSON forms of Foxglove's `PoseInFrame` and `SceneUpdate` (the names are what
Foxglove recognises); only the fields this log uses are required. JSON has no NaN or infinity: a non-finite
float is written as the string "NaN", "Infinity" or "-Infinity" (`recorder.dumps`), so a real number's
schema is `REAL`, a number or one of those strings.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from marlcc.shared.track import Track

FRAME = "track"
"""The world frame of the track map (x, y in metres, z up), the frame of /pose and /track."""

NON_FINITE = ("NaN", "Infinity", "-Infinity")
REAL: dict[str, Any] = {"oneOf": [{"type": "number"}, {"enum": list(NON_FINITE)}]}
"""A float as the log writes it: a number, or a non-finite one spelled as a string."""


def _array(items: dict[str, Any], description: str = "", **extra: Any) -> dict[str, Any]:
    return {"type": "array", "items": items, "description": description, **extra}


def _object(properties: dict[str, Any], description: str = "", required: tuple[str, ...] | None = None,
            **extra: Any) -> dict[str, Any]:
    return {"type": "object", "description": description, "properties": properties,
            "required": list(properties if required is None else required), **extra}


def _reals(description: str) -> dict[str, Any]:
    return _array(REAL, description)


def _matrix(description: str) -> dict[str, Any]:
    return _array(_array(REAL), description)


_NULLABLE_REAL = {"oneOf": [REAL, {"type": "null"}]}
_BY_MOUNT = {"type": "object", "additionalProperties": REAL}

BELIEF = _object({
    "mean": _reals("z = [s, d, e_psi, v, r]: along-track m, lateral m, heading error rad, speed m/s, yaw rate "
                   "rad/s"),
    "cov": _matrix("5 x 5 covariance of z"),
    "valid": {"type": "boolean", "description": "the estimator trusts the belief"},
}, "the car's own-state belief")

PEER = _object({
    "car_id": {"type": "integer"}, "seq": {"type": "integer"}, "stamp_s": REAL,
    "mean": _reals("the peer's z"), "cov": _matrix("the peer's covariance"), "path_id": {"type": "integer"},
    "valid": {"type": "boolean"}, "target_speed_mps": REAL, "accel_along_mps2": REAL,
    "accel_lateral_mps2": REAL, "epoch": {"type": "integer"},
}, "a peer's broadcast belief as received (shared.belief.Belief)")

SAMPLE = _object({
    "imu_accel_xy": {"oneOf": [_reals("mean body-frame acceleration m/s^2 of this tick's IMU packets"),
                               {"type": "null"}]},
    "imu_gyro_z": _NULLABLE_REAL,
    "ranges_new": {**_BY_MOUNT, "description": "mount -> newest range (m) that arrived since the last tick"},
    "ranges_fresh": {**_BY_MOUNT, "description": "mount -> latest range (m) not older than the stale limit"},
    "front_closing_mps": REAL,
    "imu_age_s": _NULLABLE_REAL, "ranges_age_s": _NULLABLE_REAL,
    "device_health": {"type": "object", "additionalProperties": {"type": "string"},
                      "description": "device -> ok or why not"},
    "front_rate_ok": {"type": "boolean"}, "actuator_ok": {"type": "boolean"}, "outputs_held": {"type": "boolean"},
}, "the device inputs of the tick", required=("imu_accel_xy", "imu_gyro_z", "ranges_new", "ranges_fresh",
                                               "front_closing_mps"))

TICK = _object({
    "tick": {"type": "integer", "minimum": 0}, "now_s": REAL, "wall_s": REAL, "dt_s": REAL, "lag_s": REAL,
    "missed_deadlines": {"type": "integer", "minimum": 0},
    "sample": SAMPLE,
    "peers": _array(PEER, "the peer beliefs this tick used"),
    "belief": BELIEF,
    "observation": {"oneOf": [_reals("the policy's input (shared.observation.LAYOUT)"), {"type": "null"}]},
    "virtual": _reals("nu = (s'', d''), m/s^2, the controller's virtual control"),
    "fl_command": _reals("u = [v_cmd, kappa_cmd] after feedback linearization"),
    "controller": {"type": "string", "description": "policy | cacc | cacc-fallback"},
    "command": _object({"speed_mps": REAL, "steering_rad": REAL,
                        "state": {"type": "string", "description": "the safety guard's state (ok or why not)"}},
                       "what went to the motor, after the safety guard"),
    "stages_s": {"type": "object", "additionalProperties": REAL, "description": "CPU seconds per stage"},
    "cpu_s": REAL,
}, "one control tick")
TICK.update({"$schema": "https://json-schema.org/draft/2020-12/schema", "title": "marlcc.Tick"})

CONFIG = {"$schema": "https://json-schema.org/draft/2020-12/schema", "title": "marlcc.Config",
          **_object({"config": {"type": "object", "description": "the car's config (vehicle.config.CarConfig)"},
                     "policy_metadata": {"oneOf": [{"type": "object"}, {"type": "null"}],
                                         "description": "the ONNX policy's metadata, null without a policy"}},
                    "the run's config")}

EVENT = {"$schema": "https://json-schema.org/draft/2020-12/schema", "title": "marlcc.Event",
         **_object({"event": {"type": "string"}}, "something rare (the stop)", additionalProperties=True)}

_VEC3 = _object({"x": {"type": "number"}, "y": {"type": "number"}, "z": {"type": "number"}})
_QUAT = _object({"x": {"type": "number"}, "y": {"type": "number"}, "z": {"type": "number"}, "w": {"type": "number"}})
_TIME = _object({"sec": {"type": "integer", "minimum": 0}, "nsec": {"type": "integer", "minimum": 0}})
_POSE = _object({"position": _VEC3, "orientation": _QUAT})
_COLOR = _object({"r": {"type": "number"}, "g": {"type": "number"}, "b": {"type": "number"}, "a": {"type": "number"}})

POSE_IN_FRAME = {"$schema": "https://json-schema.org/draft/2020-12/schema", "title": "foxglove.PoseInFrame",
                 **_object({"timestamp": _TIME, "frame_id": {"type": "string"}, "pose": _POSE},
                           "A timestamped pose for an object or reference frame in 3D space")}

_LINE = _object({
    "type": {"type": "integer", "enum": [0, 1, 2], "description": "0 LINE_STRIP, 1 LINE_LOOP, 2 LINE_LIST"},
    "pose": _POSE, "thickness": {"type": "number"}, "scale_invariant": {"type": "boolean"},
    "points": _array(_VEC3), "color": _COLOR, "colors": _array(_COLOR), "indices": _array({"type": "integer"}),
})
_ENTITY = _object({
    "timestamp": _TIME, "frame_id": {"type": "string"}, "id": {"type": "string"}, "lifetime": _TIME,
    "frame_locked": {"type": "boolean"}, "metadata": _array(_object({"key": {"type": "string"},
                                                                      "value": {"type": "string"}})),
    "lines": _array(_LINE),
}, required=("timestamp", "frame_id", "id", "lifetime", "frame_locked", "lines"))
SCENE_UPDATE = {"$schema": "https://json-schema.org/draft/2020-12/schema", "title": "foxglove.SceneUpdate",
                **_object({"deletions": _array({"type": "object"}), "entities": _array(_ENTITY)},
                          "An update to the entities displayed in a 3D scene")}

CHANNELS: dict[str, tuple[str, dict[str, Any]]] = {
    "/config": ("marlcc.Config", CONFIG),
    "/tick": ("marlcc.Tick", TICK),
    "/event": ("marlcc.Event", EVENT),
    "/pose": ("foxglove.PoseInFrame", POSE_IN_FRAME),
    "/track": ("foxglove.SceneUpdate", SCENE_UPDATE),
}
"""topic -> (schema name, JSON Schema) of every channel a log has."""


def stamp(wall_s: float) -> dict[str, int]:
    """Foxglove's time {sec, nsec} of a wall-clock time in seconds."""
    ns = int(round(wall_s * 1e9))
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


def _point(x: float, y: float) -> dict[str, float]:
    return {"x": float(x), "y": float(y), "z": 0.0}


def pose_in_frame(track: Track, mean: np.ndarray, wall_s: float) -> dict[str, Any] | None:
    """The belief z = [s, d, e_psi, ...] as a foxglove.PoseInFrame in the track's world frame (yaw: the lane's
    heading at s plus e_psi); None when the belief is not finite."""
    s, d, e_psi = (float(v) for v in mean[:3])
    if not all(math.isfinite(v) for v in (s, d, e_psi)):
        return None
    x, y, heading = (float(np.asarray(v)) for v in track.to_world(np.array(s), np.array(d)))
    yaw = heading + e_psi
    return {"timestamp": stamp(wall_s), "frame_id": FRAME,
            "pose": {"position": _point(x, y), "orientation": {"x": 0.0, "y": 0.0, "z": math.sin(yaw / 2),
                                                              "w": math.cos(yaw / 2)}}}


def track_scene(track: Track, wall_s: float, centre_step_m: float = 0.05) -> dict[str, Any]:
    """The track as a foxglove.SceneUpdate: its walls (a grey LINE_LIST, `Track.walls`) and its centre line
    (a thin LINE_STRIP), one entity that lives for ever."""
    walls = [_point(*p) for x1, y1, x2, y2 in track.walls for p in ((x1, y1), (x2, y2))]
    _, centre = track.centreline(centre_step_m)
    if track.closed:
        centre = np.vstack([centre, centre[:1]])
    identity = {"position": _point(0.0, 0.0), "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}

    def line(kind: int, points: list[dict[str, float]], thickness: float, grey: float) -> dict[str, Any]:
        return {"type": kind, "pose": identity, "thickness": thickness, "scale_invariant": False, "points": points,
                "color": {"r": grey, "g": grey, "b": grey, "a": 1.0}, "colors": [], "indices": []}

    entity = {"timestamp": stamp(wall_s), "frame_id": FRAME, "id": "track", "lifetime": {"sec": 0, "nsec": 0},
              "frame_locked": False, "metadata": [],
              "lines": [line(2, walls, 0.02, 0.45), line(0, [_point(x, y) for x, y in centre], 0.005, 0.75)]}
    return {"deletions": [], "entities": [entity]}
