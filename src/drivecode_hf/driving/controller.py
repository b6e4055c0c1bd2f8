"""From a generated answer to a continuous highway-env command: speed PID, pure pursuit, safe fallback.

This module owns the low-level control of the closed loop (docs/driving.md, "Controller"):

* **Longitudinal**: a PID on the speed error `v_target - v`, where `v_target` is the answer's `Speed` (the
  speed the ego should have one policy step, 0.5 s, later). With the default `kp = 1 / dt` a perfect answer is
  reached in exactly one policy step (the command is held for the whole step); the integral term removes a
  constant bias of the model. Output clipped to `accel_limits` (highway-env's `ContinuousAction` range, +-5).
* **Lateral**: pure pursuit on the answer's waypoints (ego frame, x forward, y right, metres). The look-ahead
  point lies on the polyline origin -> waypoint 1 -> ... -> waypoint 6 at arc length
  `max(min_lookahead_m, lookahead_time_s * v)`; its curvature `k = 2 y / d^2` is turned into a front-wheel
  angle for highway-env's bicycle model (reference point at the centre, `L / 2` to each axle):
  `beta = asin(k L / 2)`, `delta = atan(2 tan beta)`. Positive steering turns right (highway-env's sign, the
  answer's sign). `steer_source="steer"` uses the answer's `Steering` number instead, `"blend"` averages both.
* **Fallback**: when the numbers the controller needs are missing or not finite, the ego keeps its lane (pure
  pursuit on a point of the current lane's centre line) and slows gently (`fallback_decel`). The caller counts
  it as an infraction; it never raises.

No simulator import here: lane points are passed in, so everything is unit-testable.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import Any

from ..data.highway import to_ego_frame

__all__ = [
    "Command",
    "ControllerConfig",
    "DrivingController",
    "SpeedPID",
    "curvature_to_steer_deg",
    "lane_keeping_point",
    "lookahead_point",
    "pure_pursuit_steer_deg",
]

VEHICLE_LENGTH_M = 5.0
"""highway-env's `Vehicle.LENGTH` (its bicycle model puts each axle `LENGTH / 2` from the reference point)."""


@dataclass
class ControllerConfig:
    """Gains and limits of `DrivingController` (all saved into `results.json`).

    Args:
        dt (`float`, *optional*, defaults to 0.5): seconds between two policy steps (the command is held that long).
        kp (`float`, *optional*, defaults to 2.0): 1/s, proportional gain on the speed error (`1 / dt` = reach the
            answer's speed in one step).
        ki (`float`, *optional*, defaults to 0.1): 1/s^2, integral gain.
        kd (`float`, *optional*, defaults to 0.0): derivative gain (the target jumps between steps, so off).
        integral_limit (`float`, *optional*, defaults to 10.0): m, anti-windup bound of the integrated error.
        accel_limits (`tuple[float, float]`, *optional*, defaults to `(-5.0, 5.0)`): m/s^2.
        max_steer_deg (`float`, *optional*, defaults to 45.0): steering clip (highway-env's continuous range).
        max_speed (`float`, *optional*, defaults to 40.0): m/s, target speeds are clipped to `[0, max_speed]`.
        lookahead_time_s (`float`, *optional*, defaults to 0.8): look-ahead distance = this x speed ...
        min_lookahead_m (`float`, *optional*, defaults to 8.0): ... but at least this many metres.
        steer_source (`str`, *optional*, defaults to `"waypoints"`): `"waypoints"` (pure pursuit), `"steer"` (the
            answer's steering number) or `"blend"` (their mean). Either source is used alone when the other is
            missing.
        fallback_decel (`float`, *optional*, defaults to 1.0): m/s^2, gentle braking of the fallback action.
        vehicle_length (`float`, *optional*, defaults to 5.0): m, highway-env's vehicle length.
    """

    dt: float = 0.5
    kp: float = 2.0
    ki: float = 0.1
    kd: float = 0.0
    integral_limit: float = 10.0
    accel_limits: tuple[float, float] = (-5.0, 5.0)
    max_steer_deg: float = 45.0
    max_speed: float = 40.0
    lookahead_time_s: float = 0.8
    min_lookahead_m: float = 8.0
    steer_source: str = "waypoints"
    fallback_decel: float = 1.0
    vehicle_length: float = VEHICLE_LENGTH_M

    def __post_init__(self) -> None:
        if self.steer_source not in ("waypoints", "steer", "blend"):
            raise ValueError(
                f"ControllerConfig.steer_source must be 'waypoints', 'steer' or 'blend', got {self.steer_source!r}"
            )
        # (NaN passed `dt <= 0`, and nothing else was checked: a NaN gain, limit or length gave full throttle, full
        # braking or a NaN steering command without a word; reversed `accel_limits` always gave their low end)
        for name in ("dt", "max_speed", "min_lookahead_m", "vehicle_length", "max_steer_deg"):
            if not _finite(getattr(self, name)) or float(getattr(self, name)) <= 0:
                raise ValueError(
                    f"ControllerConfig.{name} must be a finite number > 0, got {getattr(self, name)!r}"
                )
        for name in ("kp", "ki", "kd", "integral_limit", "lookahead_time_s", "fallback_decel"):
            if not _finite(getattr(self, name)) or float(getattr(self, name)) < 0:
                raise ValueError(
                    f"ControllerConfig.{name} must be a finite number >= 0, got {getattr(self, name)!r}"
                )
        limits = tuple(self.accel_limits)
        if len(limits) != 2 or not all(_finite(v) for v in limits) or not limits[0] <= 0 <= limits[1]:
            raise ValueError(
                f"ControllerConfig.accel_limits must be finite (low, high) with low <= 0 <= high, got "
                f"{self.accel_limits!r}"
            )

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class Command:
    """One continuous command, held for a policy step.

    Args:
        accel (`float`): m/s^2.
        steer_deg (`float`): degrees, positive = right.
        fallback (`bool`, *optional*, defaults to `False`): the safe fallback replaced an unusable answer.
        reason (`str`, *optional*): why the fallback was taken.
    """

    accel: float
    steer_deg: float
    fallback: bool = False
    reason: str | None = None

    def to_highway_action(self) -> dict[str, float]:
        """The dict a highway-env `Vehicle.action` holds (acceleration m/s^2, steering rad)."""
        return {"acceleration": float(self.accel), "steering": math.radians(float(self.steer_deg))}


def _finite(value: Any) -> bool:
    try:
        return value is not None and math.isfinite(float(value))
    except (TypeError, ValueError):
        return False


class SpeedPID:
    """A discrete PID on the speed error, sampled every `dt` seconds, with a clamped integral.

    Args:
        kp, ki, kd (`float`): gains (see `ControllerConfig`).
        dt (`float`): seconds per call.
        integral_limit (`float`): bound of the integrated error (m).
        limits (`tuple[float, float]`): output clip (m/s^2).
    """

    def __init__(
        self, kp: float, ki: float, kd: float, dt: float, integral_limit: float, limits: tuple[float, float]
    ) -> None:
        self.kp, self.ki, self.kd, self.dt = kp, ki, kd, dt
        self.integral_limit = integral_limit
        self.limits = limits
        self.reset()

    def reset(self) -> None:
        self.integral = 0.0
        self.previous_error: float | None = None

    def __call__(self, target: float, current: float) -> float:
        error = float(target) - float(current)
        self.integral = max(-self.integral_limit, min(self.integral_limit, self.integral + error * self.dt))
        derivative = 0.0 if self.previous_error is None else (error - self.previous_error) / self.dt
        self.previous_error = error
        out = self.kp * error + self.ki * self.integral + self.kd * derivative
        return max(self.limits[0], min(self.limits[1], out))


def lookahead_point(waypoints: Sequence[Sequence[float]], distance: float) -> tuple[float, float]:
    """The point at arc length `distance` along origin -> waypoints (linear interpolation).

    Beyond the last waypoint the last segment is extended; an empty or all-zero path gives `(distance, 0)`.

    Args:
        waypoints (`Sequence` of `(x, y)`): ego frame, metres.
        distance (`float`): metres (> 0).
    """
    prev = (0.0, 0.0)
    travelled = 0.0
    last_dir = (1.0, 0.0)
    for point in waypoints:
        x, y = float(point[0]), float(point[1])
        seg = math.hypot(x - prev[0], y - prev[1])
        if seg > 1e-9:
            last_dir = ((x - prev[0]) / seg, (y - prev[1]) / seg)
            if travelled + seg >= distance:
                t = (distance - travelled) / seg
                return prev[0] + t * (x - prev[0]), prev[1] + t * (y - prev[1])
            travelled += seg
        prev = (x, y)
    rest = distance - travelled
    return prev[0] + rest * last_dir[0], prev[1] + rest * last_dir[1]


def curvature_to_steer_deg(curvature: float, vehicle_length: float = VEHICLE_LENGTH_M) -> float:
    """Front-wheel angle (degrees) that makes highway-env's bicycle model follow `curvature` (1/m, + = right).

    highway-env integrates `heading' = v sin(beta) / (L / 2)` with `beta = atan(tan(delta) / 2)`, so a path of
    curvature `k` needs `sin(beta) = k L / 2`.
    """
    s = max(-1.0, min(1.0, curvature * vehicle_length / 2.0))
    beta = math.asin(s)
    return math.degrees(math.atan(2.0 * math.tan(beta)))


def pure_pursuit_steer_deg(
    target: Sequence[float], vehicle_length: float = VEHICLE_LENGTH_M, max_steer_deg: float = 45.0
) -> float:
    """Pure pursuit towards `target` (ego frame x forward, y right): curvature `2 y / d^2`, clipped steering."""
    x, y = float(target[0]), float(target[1])
    d2 = x * x + y * y
    if d2 < 1e-6:
        return 0.0
    steer = curvature_to_steer_deg(2.0 * y / d2, vehicle_length)
    if x < 0:  # target behind: turn fully towards its side
        steer = math.copysign(max_steer_deg, y if y != 0 else 1.0)
    return max(-max_steer_deg, min(max_steer_deg, steer))


def lane_keeping_point(vehicle: Any, distance: float, lane: Any = None) -> tuple[float, float]:
    """The centre-line point of `lane` (default: the vehicle's current lane) `distance` metres ahead, ego frame.

    Works with any highway-env vehicle (`position`, `heading`, `lane_index`, `road.network`).
    """
    if lane is None:
        lane = vehicle.road.network.get_lane(vehicle.lane_index)
    s, _ = lane.local_coordinates(vehicle.position)
    px, py = lane.position(s + distance, 0.0)
    return to_ego_frame((px, py), vehicle.position, vehicle.heading)


class DrivingController:
    """Turns an answer's numbers into a `Command` (speed PID + pure pursuit), or the safe fallback.

    Args:
        config (`ControllerConfig`, *optional*): gains and limits.
    """

    def __init__(self, config: ControllerConfig | None = None) -> None:
        self.config = config or ControllerConfig()
        c = self.config
        self.pid = SpeedPID(c.kp, c.ki, c.kd, c.dt, c.integral_limit, c.accel_limits)

    def reset(self) -> None:
        self.pid.reset()

    def lookahead(self, speed: float) -> float:
        return max(self.config.min_lookahead_m, self.config.lookahead_time_s * max(float(speed), 0.0))

    def usable(self, answer: Any) -> tuple[bool, str | None]:
        """Whether `answer` (a `ParsedAnswer` or anything with `speed`, `steer`, `waypoints`) can drive.

        Needs a finite speed and a finite steering source (waypoints or steering, per `steer_source`).
        """
        if answer is None:
            return False, "no answer"
        if not _finite(getattr(answer, "speed", None)):
            return False, "speed missing or not finite"
        has_wp = self._waypoints_ok(getattr(answer, "waypoints", None))
        has_steer = _finite(getattr(answer, "steer", None))
        if not (has_wp or has_steer):
            return False, "neither finite waypoints nor a finite steering angle"
        return True, None

    @staticmethod
    def _waypoints_ok(waypoints: Any) -> bool:
        return bool(waypoints) and all(len(p) == 2 and _finite(p[0]) and _finite(p[1]) for p in waypoints)

    def command(self, answer: Any, speed: float, lane_point: Sequence[float] | None = None) -> Command:
        """The command for one policy step.

        Args:
            answer: a `ParsedAnswer` (or `None`).
            speed (`float`): the ego's current speed (m/s).
            lane_point (`(x, y)`, *optional*): ego-frame centre-line point for the fallback's lane keeping
                (straight ahead when missing).
        """
        ok, reason = self.usable(answer)
        if not ok:
            return self.fallback(speed, lane_point, reason)
        c = self.config
        target = max(0.0, min(c.max_speed, float(answer.speed)))
        # Never brake through standstill within the held step (highway-env would drive backwards).
        accel = max(self.pid(target, speed), -max(float(speed), 0.0) / c.dt)
        steer_wp = None
        if self._waypoints_ok(answer.waypoints):
            point = lookahead_point(answer.waypoints, self.lookahead(speed))
            steer_wp = pure_pursuit_steer_deg(point, c.vehicle_length, c.max_steer_deg)
        steer_num = float(answer.steer) if _finite(answer.steer) else None
        if c.steer_source == "waypoints":
            steer = steer_wp if steer_wp is not None else steer_num
        elif c.steer_source == "steer":
            steer = steer_num if steer_num is not None else steer_wp
        else:
            both = [v for v in (steer_wp, steer_num) if v is not None]
            steer = sum(both) / len(both)
        steer = max(-c.max_steer_deg, min(c.max_steer_deg, float(steer)))
        return Command(accel=accel, steer_deg=steer)

    def fallback(self, speed: float, lane_point: Sequence[float] | None, reason: str | None) -> Command:
        """Keep the lane, brake gently (never below standstill); the PID integral is left untouched."""
        c = self.config
        point = lane_point if lane_point is not None else (self.lookahead(speed), 0.0)
        steer = pure_pursuit_steer_deg(point, c.vehicle_length, c.max_steer_deg)
        accel = max(-c.fallback_decel, -max(float(speed), 0.0) / c.dt)
        return Command(accel=accel, steer_deg=steer, fallback=True, reason=reason or "unusable answer")
