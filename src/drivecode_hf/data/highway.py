"""Driving data from `highway-env`, with a rule-based (IDM/MOBIL) ego among rule-based traffic.

This module owns the simulator side of the data: scenario configs (`SCENARIOS`), building an env with the
rule-based ego installed (`make_env`), turning the simulator state into the prompt (`DrivingStateTracker`, the
same object the closed-loop code uses at run time), labelling the policy's behaviour (`describe_behaviour`) and
writing LLaVA-style conversation JSON (`generate_dataset`). It does not own the answer format (that is
`drivecode_hf.evaluation.answers`) nor loading JSON back (`drivecode_hf.data.loaders`).

`highway_env` / `gymnasium` are an optional extra, imported inside functions only: ``import drivecode_hf.data``
works without them, and the first call that needs them raises an ImportError naming
``pip install "drivecode_hf[sim]"``.

Frames and units (see docs/data.md):

* Ego frame: origin at the ego's current position, **x forward** along the ego heading, **y to the right**
  (highway-env's world y points to the driver's right, lane 0 is the leftmost lane). Metres.
* Steering: degrees, positive turns right (highway-env's sign). Speed m/s, acceleration m/s^2.
* Policy steps are 0.5 s apart (policy 2 Hz, simulation 10 Hz), so waypoint k is the ego position k policy steps
  ahead.
"""

from __future__ import annotations

import math
import os
from collections import deque
from collections.abc import Sequence
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np

from ..evaluation.answers import ANSWER_DECIMALS, N_WAYPOINTS, format_answer

__all__ = [
    "POLICY_FREQUENCY",
    "QUESTION",
    "SCENARIOS",
    "SIMULATION_FREQUENCY",
    "WAYPOINT_INTERVAL_S",
    "DrivingStateTracker",
    "Interventions",
    "controls_to_action",
    "describe_behaviour",
    "expert_labels_here",
    "generate_dataset",
    "install_rule_based_ego",
    "make_env",
    "PROBE_FAMILIES",
    "place_leader",
    "sensitivity_probe_scenes",
    "push_ego",
    "replace_ego",
    "sample_row",
    "skip_observations",
    "state_prompt",
    "situation_counts",
    "to_ego_frame",
]

SIM_EXTRA_HINT = 'highway-env is not installed: pip install "drivecode_hf[sim]"'

POLICY_FREQUENCY = 2
"""Policy (sample) frequency in Hz: one sample every 0.5 s."""
SIMULATION_FREQUENCY = 10
"""Simulation frequency in Hz (must be a multiple of the policy frequency, see DESIGN.md §5)."""
WAYPOINT_INTERVAL_S = 1.0 / POLICY_FREQUENCY
"""Seconds between two waypoints (= one policy step)."""

QUESTION = "Predict speed, steering, acceleration, waypoints, action and justification."
"""The question that ends every prompt."""

_COMMON = {
    "simulation_frequency": SIMULATION_FREQUENCY,
    "policy_frequency": POLICY_FREQUENCY,
    "other_vehicles_type": "highway_env.vehicle.behavior.IDMVehicle",
}

SCENARIOS: dict[str, dict[str, Any]] = {
    # In-distribution scenarios.
    "highway": {
        "env_id": "highway-v0",
        # highway-env spawns the traffic ahead of the ego; cars beyond the 10th stay out of reach within 20 s
        # (same labels with 15), and the step cost grows with the square of the count.
        "config": {"lanes_count": 3, "vehicles_count": 10, "vehicles_density": 1.0, "duration": 1000},
        "description": "3-lane highway, 10 rule-based cars",
    },
    "merge": {
        "env_id": "merge-v1",
        "config": {},
        "description": "2-lane highway with an on-ramp merge (merge-v1)",
    },
    # Out-of-distribution scenarios (other lane counts, denser traffic).
    "dense": {
        "env_id": "highway-v0",
        "config": {"lanes_count": 4, "vehicles_count": 20, "vehicles_density": 1.6, "duration": 1000},
        "description": "4-lane highway, 20 cars, 1.6x density (out of distribution)",
    },
    "merge3": {
        "env_id": "merge-generic-v1",
        "config": {"lanes_count": 3, "vehicles_count": 6},
        "description": "3-lane highway with an on-ramp merge (merge-generic-v1, out of distribution)",
    },
}
"""Scenario name -> gymnasium id, config overrides and a description."""

# Merge roads end at x ≈ 460 m (merge-v1) / after_merge_length past the merge; stop sampling 10 m before the
# end so every kept waypoint lies on the road.
_ROAD_END_MARGIN = 10.0
_PERCEPTION_DISTANCE = 80.0


def _import_sim():
    try:
        import gymnasium
        import highway_env  # noqa: F401  (registers the env ids)
    except ImportError as err:  # pragma: no cover - exercised only without the extra
        raise ImportError(SIM_EXTRA_HINT) from err
    return gymnasium


_RECORDING_CLS = None


def _recording_idm_class():
    """An `IDMVehicle` that logs the command it applies at every simulation frame.

    highway-env stores only the last frame's command in `vehicle.action`; the label for a state is the command
    applied in the *first* frame after it, so we record each frame's `(acceleration, steering, lane_index,
    target_lane_index)` in `command_log`.
    """
    global _RECORDING_CLS
    if _RECORDING_CLS is None:
        _import_sim()
        from highway_env.vehicle.behavior import IDMVehicle

        class RecordingIDMVehicle(IDMVehicle):
            def __init__(self, *args, **kwargs):
                super().__init__(*args, **kwargs)
                self.command_log: list[tuple[float, float, tuple, tuple]] = []

            def act(self, action=None):
                super().act(action)
                self.command_log.append(
                    (
                        float(self.action.get("acceleration", 0.0)),
                        float(self.action.get("steering", 0.0)),
                        self.lane_index,
                        self.target_lane_index,
                    )
                )

        _RECORDING_CLS = RecordingIDMVehicle
    return _RECORDING_CLS


EGO_COLOR = (50, 200, 0)
"""The ego's colour in rendered frames: highway-env draws IDM vehicles blue and a plain `Vehicle` yellow; every
ego, the data's rule-based one and the closed loop's commanded one, is drawn green as its MDP ego."""


def install_rule_based_ego(env: Any) -> Any:
    """Replace the ego (an `MDPVehicle` after `reset`) by a rule-based IDM/MOBIL vehicle in the same state.

    highway-env has no config option for this (DESIGN.md §5): the new vehicle takes the old one's index in
    `road.vehicles` and becomes `env.unwrapped.vehicle`; afterwards `env.step(None)` drives it.

    Returns:
        the new ego vehicle.
    """
    new = _recording_idm_class().create_from(env.unwrapped.vehicle)
    new.color = EGO_COLOR
    return replace_ego(env, new)


def replace_ego(env: Any, new: Any) -> Any:
    """Put `new` where the env's ego is: its index in `road.vehicles`, `env.unwrapped.vehicle` and its place
    among the controlled vehicles. Returns `new`."""
    u = env.unwrapped
    old = u.vehicle
    u.road.vehicles[u.road.vehicles.index(old)] = new
    u.vehicle = new
    if getattr(u, "controlled_vehicles", None):
        u.controlled_vehicles = [new if v is old else v for v in u.controlled_vehicles]
    return new


_WRAPPER_CLS = None


def _rule_based_wrapper_class():
    global _WRAPPER_CLS
    if _WRAPPER_CLS is None:
        gymnasium = _import_sim()

        class RuleBasedEgo(gymnasium.Wrapper):
            """Re-installs the rule-based ego after every `reset`; `step` ignores its action."""

            def reset(self, **kwargs):
                obs, info = self.env.reset(**kwargs)
                install_rule_based_ego(self.env)
                return obs, info

            def step(self, action=None):
                return self.env.step(None)

        _WRAPPER_CLS = RuleBasedEgo
    return _WRAPPER_CLS


def check_scenarios(scenarios: Sequence[str], where: str) -> tuple[str, ...]:
    """`scenarios` as a tuple of `SCENARIOS` keys, or a `ValueError` that names `where` and the bad value: a
    bare string (which would be read letter by letter), an empty sequence, unknown or repeated names."""
    if isinstance(scenarios, (str, bytes)):
        raise ValueError(
            f"{where}: scenarios must be a sequence of names, got the string {scenarios!r}; "
            f"write [{scenarios!r}] for one scenario"
        )
    scenarios = tuple(scenarios)
    if not scenarios:
        raise ValueError(f"{where}: no scenarios given; known: {sorted(SCENARIOS)}")
    unknown = [s for s in scenarios if s not in SCENARIOS]
    if unknown:
        raise ValueError(f"{where}: unknown scenarios {unknown}; known: {sorted(SCENARIOS)}")
    repeated = sorted({s for s in scenarios if scenarios.count(s) > 1})
    if (
        repeated
    ):  # (it would change the round-robin and the splits, or drive episodes twice, not add a scenario)
        raise ValueError(f"{where}: {repeated} given more than once")
    return scenarios


def make_env(
    scenario: str,
    seed: int,
    render: bool = False,
    *,
    rule_based_ego: bool = True,
    continuous_actions: bool = False,
    **overrides: Any,
) -> Any:
    """Build a highway-env env for `scenario`, already reset with `seed`.

    Args:
        scenario (`str`): a key of `SCENARIOS` ("highway", "merge", "dense", "merge3").
        seed (`int`): seed of the first `reset` (same seed -> bit-identical episode).
        render (`bool`, *optional*, defaults to `False`): `render_mode="rgb_array"`; sets
            `SDL_VIDEODRIVER=offscreen` unless already set (with `dummy` every frame is black).
        rule_based_ego (`bool`, *optional*, defaults to `True`): install the IDM/MOBIL ego after every reset
            (the env is wrapped so `env.reset(seed=...)` re-installs it and `env.step(...)` ignores its action).
            `False` keeps the controllable ego of the action type.
        continuous_actions (`bool`, *optional*, defaults to `False`): use `ContinuousAction` (acceleration +
            steering in [-1, 1], see `controls_to_action`) instead of `DiscreteMetaAction`. Only meaningful with
            `rule_based_ego=False`.
        **overrides: highway-env config entries that replace the scenario's (e.g. `vehicles_count=10`).

    Returns:
        the gymnasium env (`env.unwrapped` is the highway-env `AbstractEnv`).
    """
    gymnasium = _import_sim()
    if scenario not in SCENARIOS:
        raise ValueError(f"unknown scenario {scenario!r}; known: {sorted(SCENARIOS)}")
    spec = SCENARIOS[scenario]
    config = {**_COMMON, **spec["config"], **overrides}
    if continuous_actions:
        config["action"] = {"type": "ContinuousAction", "longitudinal": True, "lateral": True}
    if config["simulation_frequency"] % config["policy_frequency"]:
        raise ValueError(
            f"policy_frequency {config['policy_frequency']} must divide simulation_frequency "
            f"{config['simulation_frequency']} (otherwise env.time drifts)"
        )
    if render:
        os.environ.setdefault("SDL_VIDEODRIVER", "offscreen")
    env = gymnasium.make(spec["env_id"], config=config, render_mode="rgb_array" if render else None)
    if rule_based_ego:
        env = _rule_based_wrapper_class()(env)
    env.reset(seed=seed)
    return env


def controls_to_action(env: Any, accel: float, steer_deg: float):
    """Physical controls -> the normalised `[accel, steer]` array a `ContinuousAction` env expects.

    Args:
        env: an env built with `continuous_actions=True`.
        accel (`float`): m/s^2.
        steer_deg (`float`): degrees, positive = right.
    """
    import numpy as np

    action_type = env.unwrapped.action_type
    lo_a, hi_a = action_type.acceleration_range
    lo_s, hi_s = action_type.steering_range
    a = (float(accel) - lo_a) / (hi_a - lo_a) * 2.0 - 1.0
    s = (math.radians(float(steer_deg)) - lo_s) / (hi_s - lo_s) * 2.0 - 1.0
    return np.clip(np.array([a, s], dtype=np.float32), -1.0, 1.0)


# --------------------------------------------------------------------------------------------------------------
# State -> prompt
# --------------------------------------------------------------------------------------------------------------


def _wrap_angle(rad: float) -> float:
    return (rad + math.pi) % (2 * math.pi) - math.pi


def to_ego_frame(point: Any, origin: Any, heading: float) -> tuple[float, float]:
    """World point -> ego frame (x forward, y right; world y already points right)."""
    dx, dy = float(point[0] - origin[0]), float(point[1] - origin[1])
    c, s = math.cos(heading), math.sin(heading)
    return dx * c + dy * s, -dx * s + dy * c


def _fmt(value: float, decimals: int = ANSWER_DECIMALS) -> str:
    text = f"{float(value):.{decimals}f}"
    return f"{0.0:.{decimals}f}" if float(text) == 0.0 else text


def _lanes_across_node(network: Any, ego_lane: tuple, other_lane: tuple) -> int | None:
    """Lanes from the ego's lane to `other_lane`, a lane of the road just ahead or just behind the ego's road.

    highway-env cuts one highway into roads at nodes (merge roads: `a -> b -> c -> d`), so the car in front in the
    ego's own lane may be on the next road. A lane of the road ahead (it starts at the node where the ego's road
    ends) is placed by where it starts, one of the road behind by where it ends, measured on the ego's lane at that
    node in lane widths (a lane that begins at the node, like the merge lane, is placed where it begins). `None`:
    another road (not ahead or behind, not at the node, or between two lanes).
    """
    ego, other = network.get_lane(ego_lane), network.get_lane(other_lane)
    if other_lane[0] == ego_lane[1]:  # the road ahead
        s_node, point = float(ego.length), other.position(0.0, 0.0)
    elif other_lane[1] == ego_lane[0]:  # the road behind
        s_node, point = 0.0, other.position(float(other.length), 0.0)
    else:
        return None
    s, lateral = ego.local_coordinates(point)
    width = float(ego.width_at(s_node))
    lanes = round(float(lateral) / width)
    if abs(float(s) - s_node) > 1.0 or abs(float(lateral) - lanes * width) > 0.25 * width:
        return None
    return int(lanes)


def _lane_relation(network: Any, ego_lane: tuple, other_lane: tuple | None) -> str:
    """Where `other_lane` lies from the ego's lane: `same lane`, `left lane`, `right lane`, `far left lane`,
    `far right lane`, or `other road` (no lane, or a road that is not the ego's, nor its continuation across a
    node: `_lanes_across_node`)."""
    if not other_lane:
        return "other road"
    if ego_lane[:2] == other_lane[:2]:
        diff = other_lane[2] - ego_lane[2]
    else:
        diff = _lanes_across_node(network, ego_lane, other_lane)
        if diff is None:
            return "other road"
    return {0: "same lane", -1: "left lane", 1: "right lane"}.get(
        diff, "far left lane" if diff < 0 else "far right lane"
    )


class DrivingStateTracker:
    """Keeps the ego's recent history and writes the prompt, identically at data-generation and run time.

    Call `reset(env)` after each `env.reset`, then `update(env)` after each `env.step`; `prompt()` describes the
    current state. `env` may be the gymnasium env or its `unwrapped` highway-env.

    Args:
        history (`int`, *optional*, defaults to 4): speeds in the speed history (the oldest are padded with the
            first speed right after `reset`).
        max_vehicles (`int`, *optional*, defaults to 3): nearest vehicles described.
        perception_distance (`float`, *optional*, defaults to 80.0): metres; farther vehicles are not described.
        image (`bool`, *optional*, defaults to `False`): start the prompt with the LLaVA `<image>` placeholder.
        leader (`bool`, *optional*, defaults to `True`): start the prompt with the vehicle ahead in the ego's lane
            ("Leader: gap 25.3 m, relative speed -2.0 m/s." or "Leader: none."), whatever its distance: it is
            the car the IDM expert brakes for, so the number that decides the answer has a fixed place and is
            never cut by `perception_distance` or `max_vehicles`. `False` writes the prompts of earlier versions.
    """

    def __init__(
        self,
        history: int = 4,
        max_vehicles: int = 3,
        perception_distance: float = _PERCEPTION_DISTANCE,
        image: bool = False,
        leader: bool = True,
    ) -> None:
        self.history = history
        self.max_vehicles = max_vehicles
        self.perception_distance = perception_distance
        self.image = image
        self.leader = leader
        self._speeds: deque[float] = deque(maxlen=history + 1)
        self._env = None
        self.dt = WAYPOINT_INTERVAL_S

    def reset(self, env: Any) -> None:
        u = env.unwrapped
        self._env = u
        self.dt = 1.0 / u.config["policy_frequency"]
        self._speeds.clear()
        for _ in range(self.history + 1):
            self._speeds.append(float(u.vehicle.speed))

    def update(self, env: Any) -> None:
        u = env.unwrapped
        if self._env is None:
            self.reset(env)
            return
        self._env = u
        self._speeds.append(float(u.vehicle.speed))

    # The numbers the prompt states, as a dict (also handy for tests and analysis).
    def state(self) -> dict[str, Any]:
        if self._env is None:
            raise RuntimeError("DrivingStateTracker.state() before reset(env)")
        u = self._env
        ego = u.vehicle
        network = u.road.network
        lane_index = ego.lane_index
        lane = network.get_lane(lane_index)
        s, lateral = lane.local_coordinates(ego.position)
        speeds = list(self._speeds)
        neighbours = []
        for other in u.road.vehicles:
            if other is ego:
                continue
            x, y = to_ego_frame(other.position, ego.position, ego.heading)
            dist = math.hypot(x, y)
            if dist > self.perception_distance:
                continue
            # Relative speed along the ego's heading.
            rel_v = other.speed * math.cos(other.heading - ego.heading) - ego.speed
            neighbours.append(
                {
                    "x": x,
                    "y": y,
                    "rel_speed": rel_v,
                    "distance": dist,
                    "relation": _lane_relation(network, lane_index, other.lane_index),
                }
            )
        neighbours.sort(key=lambda n: (n["distance"], n["x"], n["y"]))
        front, _ = u.road.neighbour_vehicles(ego, lane_index)
        leader = None
        if front is not None:
            leader = {
                "gap": float(ego.lane_distance_to(front)),
                "rel_speed": float(front.speed * math.cos(front.heading - ego.heading) - ego.speed),
            }
        return {
            "leader": leader,
            "speeds": speeds[-self.history :],
            "accel": (speeds[-1] - speeds[-2]) / self.dt,
            "heading": math.degrees(_wrap_angle(ego.heading - lane.heading_at(s))),
            "offset": float(lateral),
            "lane": int(lane_index[2]) + 1,
            "speed_limit": _speed_limit(ego),
            "lanes": len(network.all_side_lanes(lane_index)),
            "n_vehicles": len(neighbours),
            "vehicles": neighbours[: self.max_vehicles],
        }

    def prompt(self) -> str:
        """The prompt for the current state, e.g. ``"Leader: gap 58.4 m, relative speed 0.1 m/s. Lane 2 of 3, limit 30 m/s, offset 0.0 m, heading 0.0
        degrees. Speed history: 20.92, 20.93, 20.94, 20.96 m/s. Acceleration: 0.03 m/s^2. 3 vehicles nearby:
        same lane (58.4, 0.0) m, 0.1 m/s; left lane (24.8, -4.0) m, -0.7 m/s; ... <QUESTION>"``.

        Speeds and acceleration have two decimals; offset, heading, vehicle positions (ego frame, x forward,
        y right) and relative speeds (along the ego heading) one. Up to `max_vehicles` nearest vehicles within
        `perception_distance`, nearest first; the count covers every vehicle in range."""
        return state_prompt(self.state(), leader=self.leader, image=self.image)


def state_prompt(state: dict[str, Any], leader: bool = True, image: bool = False) -> str:
    """The prompt `DrivingStateTracker.prompt` writes for `state` (a `DrivingStateTracker.state()` dict):
    with the leader sentence when `leader`, after an `<image>` line when `image`."""
    n = state["n_vehicles"]
    if n == 0:
        traffic = "No vehicles nearby."
    else:
        parts = [
            f"{v['relation']} ({_fmt(v['x'], 1)}, {_fmt(v['y'], 1)}) m, {_fmt(v['rel_speed'], 1)} m/s"
            for v in state["vehicles"]
        ]
        noun = "vehicle" if n == 1 else "vehicles"
        traffic = f"{n} {noun} nearby: " + "; ".join(parts) + "."
    limit = "" if state["speed_limit"] is None else f", limit {state['speed_limit']:g} m/s"
    lead = ""
    if leader:
        ld = state["leader"]
        lead = (
            "Leader: none. "
            if ld is None
            else f"Leader: gap {_fmt(ld['gap'], 1)} m, relative speed {_fmt(ld['rel_speed'], 1)} m/s. "
        )
    text = (
        f"{lead}Lane {state['lane']} of {state['lanes']}{limit}, offset {_fmt(state['offset'], 1)} m, "
        f"heading {_fmt(state['heading'], 1)} degrees. "
        f"Speed history: {', '.join(_fmt(v) for v in state['speeds'])} m/s. "
        f"Acceleration: {_fmt(state['accel'])} m/s^2. "
        f"{traffic} {QUESTION}"
    )
    return f"<image>\n{text}" if image else text


# --------------------------------------------------------------------------------------------------------------
# Behaviour -> action + justification (BDD-X style)
# --------------------------------------------------------------------------------------------------------------


def _is_merge_lane(network, lane_index) -> bool:
    """The on-ramp and the acceleration lane (forbidden lanes in highway-env's merge roads)."""
    try:
        return bool(network.get_lane(lane_index).forbidden)
    except (KeyError, AttributeError, IndexError):
        return False


def describe_behaviour(env: Any, accel_cmd: float, target_lane_index: tuple | None) -> tuple[str, str]:
    """Label what the rule-based policy does next and why, from the simulator state (BDD-X style).

    Rules, first match wins: a lane change (the target lane differs from the current lane on the same road)
    -> "The car changes to the left/right lane." because its lane ends (merge lane), to pass a slower leader,
    or for more room; else by the next acceleration command: <= -2 m/s^2 brakes hard, < -0.5 slows down
    (merging car, slower leader, above cruising speed, or keeping a gap), > 0.5 speeds up (clear road, leader
    pulling away, below cruising speed), otherwise keeps its lane at a steady speed.

    Args:
        env: the env at the current state (before the next step).
        accel_cmd (`float`): the acceleration command the policy applies next (m/s^2).
        target_lane_index (`tuple`, *optional*): the lane the policy steers to next.

    Returns:
        `(action, justification)`, two short sentences.
    """
    return _label_from_snapshot(_scene_snapshot(env), accel_cmd, target_lane_index)


# --------------------------------------------------------------------------------------------------------------
# Dataset generation
# --------------------------------------------------------------------------------------------------------------


def _round(value: float) -> float:
    out = round(float(value), ANSWER_DECIMALS)
    return 0.0 if out == 0.0 else out


def _road_end_x(u) -> float:
    """World x where a merge road ends (`math.inf` for the endless straight highway)."""
    if u.__class__.__name__.startswith("Highway"):
        return math.inf
    return farthest_lane_end_x(u)


def farthest_lane_end_x(u) -> float:
    """World x of the farthest end of a lane one may drive on (the ramp's forbidden lanes excluded)."""
    ends = [
        float(lane.position(lane.length, 0)[0])
        for tos in u.road.network.graph.values()
        for lanes in tos.values()
        for lane in lanes
        if not getattr(lane, "forbidden", False)
    ]
    return max(ends) if ends else math.inf


def _real(value: Any) -> bool:
    """A finite int or float (not a bool)."""
    return (
        not isinstance(value, bool)
        and isinstance(value, (int, float, np.integer, np.floating))
        and math.isfinite(value)
    )


@dataclass
class Interventions:
    """Situations the plain expert rarely meets, made on purpose while it drives (DART-style: the expert labels
    every state it is put in, so the data shows how to recover and how to react, not only how to cruise).

    Every `segment_steps` policy steps the generator draws, independently, whether to

    * put a car ahead in the ego's lane (`lead_fraction`): at a gap ~ U(`gap_range`) m with a relative speed
      ~ U(`rel_speed_range`) m/s (it keeps that speed), removing the cars between; the answer then depends on
      the gap and closing speed the prompt states, not on the speed history;
    * push the ego off its lane centre (`perturb_fraction`): lateral offset ~ N(0, `offset_std`) m and heading
      ~ N(0, `heading_std_deg`) degrees, then the clean expert steers back.

    States whose 3 s future crosses the next intervention are dropped (their waypoints would jump). Each sample
    records its `origin` ("expert", "lead", "recovery" or "lead+recovery").

    Besides, for each state of a *train* episode, with probability `copy_fraction`, the scene is copied, the
    copy's ego pushed the same way (offset and heading drawn as above) and the clean expert drives the copy for
    3 s: one more sample (origin "pushed copy", id suffix `-copy`), labelled from the copy, while the episode
    itself goes on untouched. A push in the episode shows the recovery for the one or two steps before the
    expert is back on the centre line; copies put an off-centre state with its recovery beside every kind of
    traffic state, which is what a policy that drifts needs to learn to read its offset and heading. Test
    episodes get no copies, so open-loop metrics keep measuring the expert's own states.

    Args:
        lead_fraction (`float`, *optional*, defaults to 0.0): probability per segment of a placed leader.
        perturb_fraction (`float`, *optional*, defaults to 0.0): probability per segment of a pushed ego.
        segment_steps (`int`, *optional*, defaults to 12): policy steps between two draws (6 s).
        gap_range (`tuple[float, float]`, *optional*, defaults to `(6.0, 60.0)`): metres, centre to centre.
        rel_speed_range (`tuple[float, float]`, *optional*, defaults to `(-6.0, 3.0)`): leader minus ego, m/s.
        offset_std (`float`, *optional*, defaults to 0.7): metres.
        heading_std_deg (`float`, *optional*, defaults to 2.0): degrees.
        copy_fraction (`float`, *optional*, defaults to 0.0): probability per train state of a pushed copy.
    """

    lead_fraction: float = 0.0
    perturb_fraction: float = 0.0
    segment_steps: int = 12
    gap_range: tuple[float, float] = (6.0, 60.0)
    rel_speed_range: tuple[float, float] = (-6.0, 3.0)
    offset_std: float = 0.7
    heading_std_deg: float = 2.0
    copy_fraction: float = 0.0

    def __post_init__(self) -> None:
        # NumPy numbers as the Python ones they equal: `generate_dataset` writes these settings into meta.json,
        # which failed after the whole simulation ("Object of type float32 is not JSON serializable").
        for field in fields(self):
            value = getattr(self, field.name)
            if isinstance(value, np.generic):
                setattr(self, field.name, value.item())
            elif isinstance(value, (tuple, list)):
                setattr(
                    self, field.name, type(value)(v.item() if isinstance(v, np.generic) else v for v in value)
                )
        for name in ("lead_fraction", "perturb_fraction", "copy_fraction"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"Interventions: {name} must be in [0, 1], got {getattr(self, name)}")
        if isinstance(self.segment_steps, bool) or not isinstance(self.segment_steps, (int, np.integer)):
            raise ValueError(f"Interventions: segment_steps must be an integer, got {self.segment_steps!r}")
        # (each failed inside the simulation naming nothing, "scale < 0", "high - low < 0", or drew leaders
        # behind the ego: every state crashed, and no sample was written)
        for name in ("offset_std", "heading_std_deg"):
            value = getattr(self, name)
            if not (_real(value) and value >= 0):
                raise ValueError(f"Interventions: {name} must be a finite number >= 0, got {value!r}")
        for name, low_bound in (("gap_range", 0.0), ("rel_speed_range", -math.inf)):
            value = getattr(self, name)
            if not (
                isinstance(value, (tuple, list))
                and len(value) == 2
                and all(_real(v) for v in value)
                and low_bound < value[0] <= value[1]
            ):
                need = "0 < low <= high" if low_bound == 0.0 else "low <= high"
                raise ValueError(
                    f"Interventions: {name} must be two finite numbers (low, high), {need}; got {value!r}"
                )
        if self.segment_steps <= N_WAYPOINTS:
            raise ValueError(
                f"Interventions: segment_steps ({self.segment_steps}) must exceed the {N_WAYPOINTS}-step future, "
                "or no state between two interventions keeps its waypoints"
            )

    @property
    def active(self) -> bool:
        return self.lead_fraction > 0 or self.perturb_fraction > 0 or self.copy_fraction > 0


def place_leader(env: Any, gap: float, rel_speed: float, clear_ahead: float | None = None) -> Any | None:
    """Put a rule-based car `gap` m ahead of the ego in its lane, driving `rel_speed` m/s faster than the ego and
    keeping that speed; cars in the ego's lane from the ego to `clear_ahead` m ahead (default: 15 m past the new
    car) are removed. Returns the new car, or `None` when the lane ends before it."""
    from highway_env import utils

    u = env.unwrapped
    ego = u.vehicle
    lane = u.road.network.get_lane(ego.lane_index)
    s, _ = lane.local_coordinates(ego.position)
    if s + gap > lane.length - 5.0:
        return None
    for other in list(u.road.vehicles):
        if other is not ego and other.lane_index == ego.lane_index:
            s_other = lane.local_coordinates(other.position)[0]
            if s < s_other < s + (gap + 15.0 if clear_ahead is None else clear_ahead):
                u.road.vehicles.remove(other)
    speed = max(0.0, float(ego.speed) + rel_speed)
    car = utils.class_from_path(u.config["other_vehicles_type"]).make_on_lane(
        u.road, ego.lane_index, s + gap, speed=speed
    )
    car.target_speed = speed
    u.road.vehicles.append(car)
    return car


def push_ego(env: Any, offset: float, heading_deg: float) -> None:
    """Move the ego `offset` m sideways (positive = right) and turn it `heading_deg` degrees off its lane."""
    u = env.unwrapped
    ego = u.vehicle
    lane = u.road.network.get_lane(ego.lane_index)
    s, lateral = lane.local_coordinates(ego.position)
    half = lane.width_at(s) / 2.0
    ego.position = lane.position(s, float(np.clip(lateral + offset, -half, half)))
    ego.heading = float(lane.heading_at(s) + math.radians(heading_deg))


def episode_splits(
    n_episodes: int, scenarios: Sequence[str], seed: int, test_fraction: float
) -> dict[int, str]:
    """The split (`"train"` or `"test"`) of each episode `generate_dataset` drives with these arguments: per
    scenario (episodes round-robin), a seeded shuffle puts `round(test_fraction * n)` of its `n` episodes in
    `test`, at least one when `n >= 2` and `test_fraction > 0`, and never all of them."""
    import numpy as np

    episode_scenario = [scenarios[e % len(scenarios)] for e in range(n_episodes)]
    split_of: dict[int, str] = {}
    rng = np.random.default_rng(seed)
    for name in dict.fromkeys(scenarios):
        eps = [e for e, s in enumerate(episode_scenario) if s == name]
        n_test = round(test_fraction * len(eps))
        if test_fraction > 0 and len(eps) >= 2:
            n_test = max(1, n_test)
        # Every scenario keeps a train episode (a lone one went to test with test_fraction > 0.5: a scenario
        # tested but never trained on, or, with one episode in all, a folder without train rows).
        n_test = min(n_test, max(len(eps) - 1, 0))
        test_eps = set(rng.permutation(eps)[:n_test].tolist()) if eps else set()
        for e in eps:
            split_of[e] = "test" if e in test_eps else "train"
    return split_of


def generate_dataset(
    out_dir: str | Path | None,
    *,
    n_episodes: int,
    steps_per_episode: int,
    scenarios: Sequence[str] = ("highway", "merge"),
    seed: int = 0,
    test_fraction: float = 0.2,
    render: bool = False,
    progress: bool = True,
    overwrite: bool = False,
    interventions: Interventions | None = None,
) -> list[dict]:
    """Drive the rule-based ego and write one LLaVA-style sample per policy step.

    Episodes go to the scenarios round-robin (episode `e` drives `scenarios[e % len(scenarios)]` with env seed
    `seed * 1_000_003 + e`), and whole episodes go to `train` or `test` (per scenario, a seeded shuffle puts
    `round(test_fraction * n)` episodes in `test`, at least one when the scenario has two or more episodes and
    `test_fraction > 0`, and always one in `train`: a scenario's only episode is a train episode). Same arguments
    -> identical samples and identical JSON files.

    Targets of the sample at policy step `i` (state `s_i`, 0.5 s apart):

    * `speed`: the ego speed at step `i + 1` (m/s), i.e. the speed the ego *will have*, not a commanded speed.
    * `steer`, `accel`: the steering (degrees, positive = right) and acceleration (m/s^2) commands the policy
      applies in the first simulation frame after `s_i` (highway-env logs only the last frame's command, so the
      ego records every frame).
    * `waypoints`: ego positions at steps `i + 1 ... i + 6` in the ego frame of step `i` (x forward, y right, m).
      Steps without 6 future positions (end of episode, crash, end of a merge road) are dropped.
    * `action`, `justification`: from `describe_behaviour`.

    All target numbers are rounded to `ANSWER_DECIMALS`, exactly as written in the answer text.

    Args:
        out_dir (`str` or `Path`, *optional*): when given, writes `train.json`, `test.json` (lists of samples),
            `meta.json` (settings, counts, file digests), a dataset card `README.md` and rendered frames under
            `images/` there (see `dataset_io`: checked before the simulation, written to a hidden sibling folder
            and renamed into place when complete, so an interrupted run leaves `out_dir` as it was).
        n_episodes (`int`): episodes over all scenarios.
        steps_per_episode (`int`): policy steps kept per episode at most (the episode runs 6 more for the future).
        scenarios (`Sequence[str]`, *optional*, defaults to `("highway", "merge")`): keys of `SCENARIOS`.
        seed (`int`, *optional*, defaults to 0): base seed.
        test_fraction (`float`, *optional*, defaults to 0.2): fraction of episodes in `test`.
        render (`bool`, *optional*, defaults to `False`): save one PNG per sample (needs `out_dir`; pillow or
            pygame writes it) and start prompts with `<image>`.
        progress (`bool`, *optional*, defaults to `True`): show a tqdm bar over episodes.
        overwrite (`bool`, *optional*, defaults to `False`): replace an `out_dir` that holds files other than a
            previous dataset (without it such a folder raises `FileExistsError` before any simulation).
        interventions (`Interventions`, *optional*): placed leaders and pushed egos (none by default); seeded
            from `seed` and the episode, so the same arguments still give identical samples.

    Returns:
        `list[dict]`: every sample, train and test, in episode order.
    """
    import numpy as np

    for name, value in (("n_episodes", n_episodes), ("steps_per_episode", steps_per_episode)):
        # (a float failed as "'float' object cannot be interpreted as an integer", naming neither; True drove 1)
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
            raise ValueError(f"generate_dataset: {name} must be an integer >= 1, got {value!r}")
    if not 0.0 <= test_fraction < 1.0:
        raise ValueError(f"test_fraction must be in [0, 1), got {test_fraction}")
    scenarios = check_scenarios(scenarios, "generate_dataset")
    if render and out_dir is None:
        raise ValueError("render=True needs an out_dir to write the frames to")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be an integer >= 0, got {seed!r}")
    # NumPy numbers as Python ones (the same values): a NumPy seed failed in highway-env's reset ("Seed must be a
    # python integer") and a NumPy count or fraction in writing meta.json, after the whole simulation
    # ("Object of type int64 is not JSON serializable"), the samples lost.
    n_episodes, steps_per_episode, seed = int(n_episodes), int(steps_per_episode), int(seed)
    if isinstance(test_fraction, np.floating):
        test_fraction = float(test_fraction)
    from .dataset_io import abandon_dataset_write, finish_dataset_write, start_dataset_write

    episode_scenario = [scenarios[e % len(scenarios)] for e in range(n_episodes)]
    split_of = episode_splits(n_episodes, scenarios, seed, test_fraction)
    if test_fraction > 0 and "test" not in split_of.values():
        import warnings

        warnings.warn(
            f"generate_dataset: the test split will be empty: {n_episodes} episode(s) over {len(scenarios)} "
            f"scenario(s) give each scenario at most one, which goes to train (test_fraction={test_fraction}); "
            "give at least two episodes per scenario for a test split",
            stacklevel=2,
        )

    envs: dict[str, Any] = {}
    samples: list[dict] = []
    # The simulator imported before anything is written: its import is slow (pygame, gymnasium), and a SIGTERM or
    # Ctrl-C in the middle of it could leave a half-imported module behind (read back as "not installed").
    _import_sim()
    # `out` is the hidden staging folder (frames are written into it during the simulation).
    out = start_dataset_write(out_dir, overwrite=overwrite) if out_dir is not None else None
    try:
        iterator = range(n_episodes)
        if progress:
            from tqdm.auto import tqdm

            iterator = tqdm(iterator, desc="highway-env episodes", unit="ep")
        if out is not None and render:
            (out / "images").mkdir(parents=True, exist_ok=True)
        for e in iterator:
            scenario = episode_scenario[e]
            env_seed = seed * 1_000_003 + e
            if scenario not in envs:
                envs[scenario] = make_env(scenario, seed=env_seed, render=render)
            env = envs[scenario]
            env.reset(seed=env_seed)
            skip_observations(env)
            samples.extend(
                _episode_samples(
                    env,
                    scenario,
                    seed,
                    e,
                    env_seed,
                    steps_per_episode,
                    split_of[e],
                    render,
                    out,
                    interventions,
                )
            )
    except BaseException:
        abandon_dataset_write(out)
        raise
    finally:
        for env in envs.values():
            env.close()

    if out is not None:
        train = [s for s in samples if s["split"] == "train"]
        test = [s for s in samples if s["split"] == "test"]
        meta = {
            "generator": "drivecode_hf.data.highway.generate_dataset",
            "settings": {
                "n_episodes": n_episodes,
                "steps_per_episode": steps_per_episode,
                "scenarios": list(scenarios),
                "seed": seed,
                "test_fraction": test_fraction,
                "render": render,
                "policy_frequency_hz": POLICY_FREQUENCY,
                "simulation_frequency_hz": SIMULATION_FREQUENCY,
                "waypoint_interval_s": WAYPOINT_INTERVAL_S,
                "n_waypoints": N_WAYPOINTS,
                "decimals": ANSWER_DECIMALS,
                "scenario_configs": {s: SCENARIOS[s] for s in dict.fromkeys(scenarios)},
                "interventions": asdict(interventions) if interventions is not None else None,
            },
            "counts": {
                "train": len(train),
                "test": len(test),
                "train_episodes": sorted({s["episode"] for s in train}),
                "test_episodes": sorted({s["episode"] for s in test}),
                "per_scenario": {
                    s: sum(1 for r in samples if r["scenario"] == s) for s in dict.fromkeys(scenarios)
                },
                "situations": situation_counts(train),
            },
            "frames": "ego frame: x forward, y right (m); steering degrees, positive right; speed m/s; "
            "accel m/s^2; speed target = ego speed 0.5 s later; steer/accel = next applied command",
        }
        try:
            finish_dataset_write(out, out_dir, samples, meta)
        except BaseException:
            abandon_dataset_write(out)
            raise
    return samples


PROBE_FAMILIES = ("gap", "closing", "offset", "heading")
"""What a sensitivity probe varies: the leader's gap, its closing speed, the ego's lateral offset and heading."""


def sensitivity_probe_scenes(
    n_scenes: int = 16,
    *,
    scenarios: Sequence[str] = ("highway", "merge"),
    seed: int = 20_000,
    warmup_steps: int = 6,
    gaps: Sequence[float] = (8.0, 16.0, 24.0, 40.0),
    rel_speeds: Sequence[float] = (-4.0, -2.0, 0.0, 2.0),
    base_gap: float = 25.0,
    offsets: Sequence[float] = (-0.6, -0.3, 0.3, 0.6),
    headings: Sequence[float] = (-3.0, -1.5, 1.5, 3.0),
) -> list[dict]:
    """Prompts that differ in one number only, each with the expert's own answer on that very scene.

    For each scene (env seed `seed + k`, scenario round-robin, after `warmup_steps` of expert driving) the scene
    is copied once per variant: `gap` places a leader at each of `gaps` (relative speed 0), `closing` one at
    `base_gap` with each of `rel_speeds`, `offset` pushes the ego by each of `offsets` (metres, positive right),
    `heading` turns it off its lane by each of `headings` (degrees, positive right) on its centre line.
    The ego lane is cleared to the farthest gap in every `gap`/`closing` variant, so only the varied number
    changes in the prompt. The expert then drives each copy for 3 s: its next speed and waypoints are the
    reference response. Seeds are fixed up front and disjoint from the data's (`seed` >= 20,000).

    Returns:
        `list[dict]`: one row per variant with `scene`, `family`, `x` (the varied value), `prompt` and the
        expert's `targets` (`speed`, `waypoints`).
    """
    import copy

    rows: list[dict] = []
    clear = max(max(gaps), base_gap) + 15.0
    envs: dict[str, Any] = {}
    try:
        for k in range(n_scenes):
            scenario = scenarios[k % len(scenarios)]
            if scenario not in envs:
                envs[scenario] = make_env(scenario, seed=seed + k)
            env = envs[scenario]
            env.reset(seed=seed + k)
            skip_observations(env)
            tracker = DrivingStateTracker()
            tracker.reset(env)
            for _ in range(warmup_steps):
                env.step(None)
                tracker.update(env)
            base = env.unwrapped
            if base.vehicle.crashed:
                continue
            variants = (
                [("gap", g, lambda e, g=g: place_leader(e, g, 0.0, clear)) for g in gaps]
                + [("closing", r, lambda e, r=r: place_leader(e, base_gap, r, clear)) for r in rel_speeds]
                + [("offset", o, lambda e, o=o: push_ego(e, o, 0.0)) for o in offsets]
                + [("heading", h, lambda e, h=h: push_ego(e, 0.0, h)) for h in headings]
            )
            for family, x, change in variants:
                twin = copy.deepcopy(base)
                if change(twin) is None and family in ("gap", "closing"):
                    continue  # the lane ends before the leader would stand
                prompt = _tracker_on(tracker, twin).prompt()
                speeds, points, _crashed = _expert_future(twin)
                if len(points) < N_WAYPOINTS:
                    continue
                rows.append(
                    {
                        "scene": k,
                        "scenario": scenario,
                        "family": family,
                        "x": float(x),
                        "prompt": prompt,
                        "targets": {"speed": _round(speeds[0]), "waypoints": points},
                    }
                )
    finally:
        for env in envs.values():
            env.close()
    return rows


def situation_counts(samples: Sequence[dict]) -> dict[str, dict[str, int]]:
    """How many samples of each `origin` (expert, placed leader, recovery) and of each labelled action."""
    origins: dict[str, int] = {}
    actions: dict[str, int] = {}
    for sample in samples:
        origin = sample.get("origin", "expert")
        origins[origin] = origins.get(origin, 0) + 1
        action = sample["targets"]["action"].removeprefix("The car ").rstrip(".")
        actions[action] = actions.get(action, 0) + 1
    return {"origin": dict(sorted(origins.items())), "action": dict(sorted(actions.items()))}


def _save_png(frame: Any, path: Path) -> None:
    """Write an `(H, W, 3)` uint8 frame as PNG with pillow when installed, else with pygame (which the `sim`
    extra already brings for rendering)."""
    try:
        from PIL import Image
    except ImportError:
        import numpy as np
        import pygame

        # pygame surfaces are (W, H): swap the axes of the (H, W, 3) frame.
        pygame.image.save(
            pygame.surfarray.make_surface(np.ascontiguousarray(frame.swapaxes(0, 1))), str(path)
        )
        return
    Image.fromarray(frame).save(path)


def skip_observations(env: Any) -> None:
    """Make `step` return a constant observation: the generator reads the simulator state directly, and the
    Kinematics observation (built through pandas) is a third of the step time. Redone after every reset,
    which rebuilds the observation type."""
    import numpy as np

    u = env.unwrapped
    space = u.observation_space
    u.observation_type.observe = lambda: np.zeros(space.shape, dtype=space.dtype)


def _tracker_on(tracker: DrivingStateTracker, env: Any) -> DrivingStateTracker:
    """A copy of `tracker` (same speed history) that describes `env` (a copied scene)."""
    import copy

    twin = copy.copy(tracker)
    twin._speeds = copy.copy(tracker._speeds)
    twin._env = env.unwrapped
    return twin


def _expert_future(twin: Any) -> tuple[list[float], list[list[float]], bool]:
    """Lets the expert drive `twin` (a copied scene) for 3 s: its speeds and positions (ego frame of the start)
    after each policy step, and whether it crashed (the lists then stop at the crash step)."""
    ego = twin.vehicle
    origin, heading = ego.position.copy(), float(ego.heading)
    speeds, points = [], []
    for _ in range(N_WAYPOINTS):
        twin.step(None)
        speeds.append(float(ego.speed))
        points.append([_round(c) for c in to_ego_frame(ego.position, origin, heading)])
        if ego.crashed:
            break
    return speeds, points, bool(ego.crashed)


def _label_twin(twin: Any, prompt: str, render: bool = False) -> dict | None:
    """The expert ego of `twin` (a copied scene, closed afterwards) drives it 3 s: the labelled state
    `sample_row` takes (prompt, pre-step scene, first-frame commands, next speed, waypoints), or `None` when it
    crashes within those 3 s."""
    state = {"prompt": prompt, "scene": _scene_snapshot(twin), "frame": twin.render() if render else None}
    ego = twin.vehicle
    ego.command_log.clear()
    try:
        speeds, points, crashed = _expert_future(twin)
    finally:
        twin.close()
    if crashed:
        return None
    accel, steer, _lane, target_lane = ego.command_log[0]
    state.update(accel=accel, steer=steer, target_lane=target_lane, next_speed=speeds[0], waypoints=points)
    return state


def _pushed_copy_sample(
    env: Any, tracker: DrivingStateTracker, offset: float, heading_deg: float, render: bool
) -> dict | None:
    """State and expert labels of a copy of the scene whose ego is pushed by `offset` m and `heading_deg`
    degrees (see `Interventions.copy_fraction`); `None` when the copy crashes within its 3 s future."""
    import copy

    twin = copy.deepcopy(env.unwrapped)  # highway-env's __deepcopy__ leaves the viewer out
    push_ego(twin, offset, heading_deg)
    return _label_twin(twin, _tracker_on(tracker, twin).prompt(), render)


def sample_row(
    st: dict,
    next_speed: float,
    waypoints: list,
    origin: str,
    scenario: str,
    seed: int,
    episode: int,
    step: int,
    split: str,
    render: bool = False,
    out: Path | None = None,
    suffix: str = "",
) -> dict:
    """One dataset row from a labelled state `st` (its `prompt`, `scene`, first-frame `accel` / `steer`,
    `target_lane` and, with `render`, `frame`): targets rounded as the answer writes them, the LLaVA-style
    conversation, id `{scenario}-s{seed}-e{episode:05d}-t{step:04d}{suffix}`."""
    action, why = _label_from_snapshot(st["scene"], st["accel"], st["target_lane"])
    targets = {
        "speed": _round(next_speed),
        "steer": _round(math.degrees(st["steer"])),
        "accel": _round(st["accel"]),
        "waypoints": waypoints,
        "action": action,
        "justification": why,
    }
    sample_id = f"{scenario}-s{seed}-e{episode:05d}-t{step:04d}{suffix}"
    sample = {
        "id": sample_id,
        "scenario": scenario,
        "episode": episode,
        "step": step,
        "split": split,
        "origin": origin,
        "conversations": [
            {"from": "human", "value": st["prompt"]},
            {"from": "gpt", "value": format_answer(targets)},
        ],
        "targets": targets,
    }
    if render and out is not None:
        rel = f"images/{sample_id}.png"
        _save_png(st["frame"], out / rel)
        sample["images"] = [rel]
    return sample


def expert_labels_here(
    env: Any, tracker: DrivingStateTracker, target_speed: float, route: Any = None
) -> dict | None:
    """The clean expert's labels for the env's current state, whoever drives its ego (a DAgger round).

    A copy of the scene gets the rule-based expert as its ego (same pose and speed; `target_speed` and `route` as
    the episode's own expert has them) and drives 3 s. Returns the labelled state `sample_row` takes, with
    `next_speed` and `waypoints`, or `None` when the expert crashes within those 3 s. The env is not changed.
    """
    import copy

    twin = copy.deepcopy(env.unwrapped)  # highway-env's __deepcopy__ leaves the viewer out
    old = twin.vehicle
    expert = _recording_idm_class()(
        twin.road, old.position.copy(), heading=float(old.heading), speed=float(old.speed),
        target_lane_index=old.lane_index, target_speed=target_speed, route=route,
    )  # fmt: skip
    replace_ego(twin, expert)
    return _label_twin(twin, tracker.prompt())


def _episode_samples(
    env: Any,
    scenario: str,
    seed: int,
    episode: int,
    env_seed: int,
    steps: int,
    split: str,
    render: bool,
    out: Path | None,
    interventions: Interventions | None = None,
) -> list[dict]:
    u = env.unwrapped
    tracker = DrivingStateTracker(image=render)
    tracker.reset(env)
    end_x = _road_end_x(u) - _ROAD_END_MARGIN
    rng = np.random.default_rng([seed, episode, 7])
    # Its own stream: copies leave the episode unchanged.
    copy_rng = np.random.default_rng([seed, episode, 11])
    copy_fraction = interventions.copy_fraction if interventions is not None and split == "train" else 0.0
    copies: dict[int, dict] = {}
    cuts: list[int] = []  # steps at which an intervention moved the scene
    origin = "expert"

    states: list[dict] = []
    for t in range(steps + N_WAYPOINTS):
        ego = u.vehicle
        if interventions is not None and interventions.active and t % interventions.segment_steps == 0:
            iv = interventions
            lead = rng.random() < iv.lead_fraction
            push = rng.random() < iv.perturb_fraction
            gap, rel = rng.uniform(*iv.gap_range), rng.uniform(*iv.rel_speed_range)
            offset, turn = rng.normal(0.0, iv.offset_std), rng.normal(0.0, iv.heading_std_deg)
            lead = lead and place_leader(env, gap, rel) is not None
            if push:
                push_ego(env, offset, turn)
            origin = {(False, False): "expert", (True, False): "lead", (False, True): "recovery"}.get(
                (lead, push), "lead+recovery"
            )
            if lead or push:
                cuts.append(t)
        state = {
            "origin": origin,
            "prompt": tracker.prompt(),
            "position": (float(ego.position[0]), float(ego.position[1])),
            "heading": float(ego.heading),
            "frame": env.render() if render else None,
        }
        if copy_fraction > 0 and t < steps and copy_rng.random() < copy_fraction:
            iv = interventions
            offset, turn = copy_rng.normal(0.0, iv.offset_std), copy_rng.normal(0.0, iv.heading_std_deg)
            pushed = _pushed_copy_sample(env, tracker, offset, turn, render)
            if pushed is not None:
                copies[t] = pushed
        ego.command_log.clear()
        # The label needs the pre-step scene but the post-step first-frame command: snapshot the scene now.
        pre = _scene_snapshot(env)
        _, _, terminated, truncated, _ = env.step(None)
        accel, steer, _lane, target_lane = ego.command_log[0]
        state.update(accel=accel, steer=steer, target_lane=target_lane, scene=pre)
        states.append(state)
        tracker.update(env)
        if ego.crashed or truncated or ego.position[0] > end_x:
            break
        if terminated and not scenario.startswith("merge"):
            break
    # Final pose (after the last step) closes the future of the earlier states.
    ego = u.vehicle
    poses = [(s["position"], s["heading"]) for s in states] + [
        ((float(ego.position[0]), float(ego.position[1])), 0.0)
    ]
    speeds = [s["scene"]["speed"] for s in states] + [float(ego.speed)]
    if ego.crashed:
        # Poses after a crash are not driving: keep only states whose 6-step future ends before the crash step.
        poses = poses[:-1]
        speeds = speeds[:-1]

    samples = []
    for i in range(min(steps, len(poses) - N_WAYPOINTS)):
        if not any(i < c <= i + N_WAYPOINTS for c in cuts):  # else the scene was moved within its 3 s future
            st = states[i]
            waypoints = [
                [_round(c) for c in to_ego_frame(poses[i + k][0], st["position"], st["heading"])]
                for k in range(1, N_WAYPOINTS + 1)
            ]
            samples.append(
                sample_row(
                    st, speeds[i + 1], waypoints, st["origin"], scenario, seed, episode, i, split, render, out
                )
            )
        if i in copies:  # a pushed copy of state i (its own future, whatever the episode did next)
            c = copies[i]
            samples.append(
                sample_row(
                    c,
                    c["next_speed"],
                    c["waypoints"],
                    "pushed copy",
                    scenario,
                    seed,
                    episode,
                    i,
                    split,
                    render,
                    out,
                    "-copy",
                )  # fmt: skip
            )
    return samples


def _speed_limit(vehicle: Any) -> float | None:
    lane = getattr(vehicle, "lane", None)
    limit = getattr(lane, "speed_limit", None)
    return None if limit is None else float(limit)


def _effective_target_speed(vehicle: Any) -> float:
    target = float(getattr(vehicle, "target_speed", vehicle.speed))
    limit = _speed_limit(vehicle)
    return min(target, limit) if limit is not None else target


def _interaction(ego: Any, leader: Any) -> float:
    if leader is None or not hasattr(ego, "desired_gap"):
        return 0.0
    gap = max(float(ego.lane_distance_to(leader)), 1e-3)
    return float((ego.desired_gap(ego, leader) / gap) ** 2)


def _scene_snapshot(env: Any) -> dict:
    """The pre-step quantities `describe_behaviour` needs, so the label matches state `s_i`."""
    u = env.unwrapped
    ego = u.vehicle
    network = u.road.network
    lane = ego.lane_index
    leader, _ = u.road.neighbour_vehicles(ego, lane)
    merging = any(
        v is not ego
        and v.lane_index
        and _is_merge_lane(network, v.lane_index)
        and 0 < v.position[0] - ego.position[0] < 60
        for v in u.road.vehicles
    )
    return {
        "lane": lane,
        "on_merge_lane": _is_merge_lane(network, lane),
        "speed": float(ego.speed),
        # IDM clips its target speed to the lane's speed limit (20 m/s on merge roads).
        "target_speed": _effective_target_speed(ego),
        "gap": float(ego.lane_distance_to(leader)) if leader is not None else math.inf,
        "leader_speed": float(leader.speed) if leader is not None else None,
        "merging_nearby": merging,
        # IDM's interaction term (d*/d)^2, d* = d0 + v T + v dv / 2 sqrt(ab): > 1 means closer than desired.
        "interaction": _interaction(ego, leader),
    }


def _label_from_snapshot(scene: dict, accel_cmd: float, target_lane: tuple | None) -> tuple[str, str]:
    lane = scene["lane"]
    v, v_set, v_lead = scene["speed"], scene["target_speed"], scene["leader_speed"]
    # The leader matters when it takes more than a quarter of the free-road IDM term (gap < 2x desired gap).
    has_leader = v_lead is not None and scene["interaction"] > 0.25
    leader_slower = has_leader and v_lead < v - 0.5
    too_close = has_leader and scene["interaction"] > 1.0
    if target_lane is not None and tuple(target_lane[:2]) == tuple(lane[:2]) and target_lane[2] != lane[2]:
        side = "left" if target_lane[2] < lane[2] else "right"
        if scene["on_merge_lane"]:
            why = "Its lane ends ahead."
        elif has_leader and v_lead < v_set - 0.5:
            why = "It passes the slower car ahead."
        else:
            why = "The other lane has more room to drive faster."
        return f"The car changes to the {side} lane.", why
    if accel_cmd <= -2.0:
        if too_close or leader_slower:
            why = "It is too close to the car ahead."
        elif v > v_set + 0.5:
            why = "It is faster than the speed limit."
        elif scene["merging_nearby"]:
            why = "It makes room for the merging car."
        else:
            why = "It must slow down quickly."
        return "The car brakes hard.", why
    if accel_cmd < -0.5:
        if scene["merging_nearby"] and not (leader_slower or too_close):
            why = "It lets the merging car in."
        elif leader_slower:
            why = "It keeps a safe distance from the slower car ahead."
        elif too_close:
            why = "It is too close to the car ahead."
        elif v > v_set + 0.5:
            why = "It slows to its cruising speed or the speed limit."
        else:
            why = (
                "It keeps a safe gap to the car ahead." if has_leader else "It adjusts to its cruising speed."
            )
        return "The car slows down.", why
    if accel_cmd > 0.5:
        if not has_leader:
            why = "The road ahead is clear."
        elif v_lead > v:
            why = "The car ahead pulls away."
        else:
            why = "It is below its cruising speed."
        return "The car speeds up.", why
    why = "It follows the car ahead at a safe distance." if has_leader else "The road ahead is clear."
    return "The car keeps its lane at a steady speed.", why
