"""Closed-loop evaluation in highway-env: episodes, Bench2Drive-style metrics, CIs, results.json, pictures.

Owns the episode loop (`run_episode`), the per-episode metrics (`EpisodeResult`), their aggregation with
bootstrap CIs over episodes (`summarize`), the comparison of several policies on the same seeds
(`run_comparison`), the markdown table (`results_markdown`) and the pictures (`plot_episodes`,
`plot_latency`). Policies and the controller live in `policies.py` / `controller.py`; the prompt comes from
`drivecode_hf.data.highway.DrivingStateTracker`, the very object that wrote the training prompts.

Metrics (docs/driving.md gives the definitions in full):

* **Route**: the road stretch `route_length = min(route_speed * n_steps * dt, road_end - 10 m - start)` ahead of
  the ego's start (every scenario's road runs along world +x). **Route completion** (RC) = progress / route
  length in `[0, 1]`. The episode ends at the route's end, at a collision, when the ego leaves the road, when it
  stalls (< 1 m/s for 5 s, Bench2Drive's "agent blocked") or after `n_steps` policy steps.
* **Infractions** and their multiplicative penalties (Bench2Drive's coefficients where one exists): collision
  0.60, off-road 0.65, fallback (an answer the controller could not use) 0.90 each.
  **Driving score** (DS) = RC x product of penalties. **Success** = RC = 1 with no infraction.
* **Mean speed** (m/s), **jerk** = mean |d accel / dt| (m/s^3, from the speed at each policy step), **comfort** =
  fraction of steps within nuPlan's comfort limits (|jerk| <= 4.13 m/s^3, |lateral accel| <= 4.89 m/s^2,
  |yaw rate| <= 0.95 rad/s, longitudinal accel in [-4.05, 2.40] m/s^2).
* **Latency**: wall time from prompt to parsed answer per policy step (median / p90, ms).
"""

from __future__ import annotations

import json
import math
import numbers
import os
import time
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np

from ..atomic_file import draw_staged, write_text_atomic
from ..data.highway import EGO_COLOR, check_scenarios, farthest_lane_end_x, replace_ego, skip_observations
from ..evaluation.comparison import seeds_bootstrap_ci, seeds_statistic
from ..evaluation.report import fmt, json_safe, with_ci
from .policies import Policy

__all__ = [
    "ANCHORS",
    "COMFORT_LIMITS",
    "INFRACTION_PENALTIES",
    "IN_DISTRIBUTION",
    "OUT_OF_DISTRIBUTION",
    "EpisodeResult",
    "EpisodeSettings",
    "combine_comparisons",
    "comfort_metrics",
    "drive_arms",
    "episodes_from_results",
    "install_commanded_ego",
    "make_anchor",
    "make_episode_env",
    "plot_episodes",
    "plot_latency",
    "results_markdown",
    "route_length",
    "drive_episodes",
    "run_comparison",
    "run_episode",
    "run_episodes_lock_step",
    "seed_grid",
    "summarize",
    "write_results",
]

IN_DISTRIBUTION = ("highway", "merge")
"""Scenarios of the training data (`drivecode data` / `drivecode demo` defaults)."""
OUT_OF_DISTRIBUTION = ("dense", "merge3")
"""Scenarios never seen in training: 4 lanes and denser traffic; a 3-lane merge road."""

INFRACTION_PENALTIES = {"collision": 0.60, "off_road": 0.65, "fallback": 0.90}
"""Multiplicative penalty per infraction (Bench2Drive: vehicle collision 0.60, layout collision 0.65)."""

COMFORT_LIMITS = {
    "jerk": 4.13,
    "lateral_accel": 4.89,
    "yaw_rate": 0.95,
    "accel_min": -4.05,
    "accel_max": 2.40,
}
"""nuPlan's comfort thresholds (as used by Bench2Drive's comfortness)."""

ROAD_END_MARGIN_M = 10.0
STALL_SPEED = 1.0
STALL_SECONDS = 5.0
OFF_ROAD_MARGIN_M = 1.0
"""The ego centre may be this far past the edge of the nearest lane (its body is then fully off the road)."""

SUMMARY_METRICS = (
    "driving_score",
    "route_completion",
    "infraction_penalty",
    "success",
    "collision",
    "off_road",
    "fallback_rate",
    "mean_speed",
    "jerk",
    "comfort",
)


@dataclass
class EpisodeSettings:
    """How long an episode runs and how long its route is.

    Args:
        n_steps (`int`, *optional*, defaults to 40): policy steps at most (0.5 s each).
        route_speed (`float`, *optional*, defaults to 15.0): m/s; the route is `route_speed * n_steps * dt` long
            (clipped to the road's end), so an ego averaging less than this cannot finish it.
    """

    n_steps: int = 40
    route_speed: float = 15.0

    def __post_init__(self) -> None:
        # (NaN passed `< 1` / `<= 0`: a NaN route speed gave every episode a 1 m route, "completed" at step 1 with
        # driving score 1; a NaN step count never ended an episode by time)
        if isinstance(self.n_steps, bool) or not (
            isinstance(self.n_steps, numbers.Real) and float(self.n_steps).is_integer() and self.n_steps >= 1
        ):
            raise ValueError(f"EpisodeSettings.n_steps must be a whole number >= 1, got {self.n_steps!r}")
        if isinstance(self.route_speed, bool) or not (
            isinstance(self.route_speed, numbers.Real) and 0 < self.route_speed < math.inf
        ):
            raise ValueError(
                f"EpisodeSettings.route_speed must be a finite number > 0, got {self.route_speed!r}"
            )


@dataclass
class EpisodeResult:
    """Everything measured in one episode (one policy, one scenario, one seed)."""

    policy: str
    scenario: str
    seed: int
    steps: int
    end_reason: str
    route_length: float
    progress: float
    route_completion: float
    collisions: int
    off_road: int
    fallbacks: int
    stalled: bool
    infraction_penalty: float
    driving_score: float
    success: bool
    mean_speed: float
    jerk: float
    comfort: float
    latencies_ms: list[float] = field(default_factory=list)
    trajectory: list[list[float]] = field(default_factory=list)
    fallback_reasons: list[str] = field(default_factory=list)
    example_answers: list[str] = field(default_factory=list)
    batch_sizes: list[int] = field(default_factory=list)

    @property
    def fallback_rate(self) -> float:
        return self.fallbacks / max(self.steps, 1)

    def to_dict(self, with_trajectory: bool = True) -> dict:
        out = asdict(self)
        out["fallback_rate"] = self.fallback_rate
        if not with_trajectory:
            out.pop("trajectory")
        return out


# --------------------------------------------------------------------------------------------------------------
# Environment
# --------------------------------------------------------------------------------------------------------------


_COMMANDED_CLS = None


def _commanded_vehicle_class():
    """highway-env's kinematic `Vehicle` under a name of its own, nothing else changed: its renderer draws tyres on
    a vehicle whose type is exactly `Vehicle`, and the data's rule-based ego has none, so a rendered frame of the
    closed loop would differ from the training frame of the same state by the ego's tyres."""
    global _COMMANDED_CLS
    if _COMMANDED_CLS is None:
        from highway_env.vehicle.kinematics import Vehicle

        class CommandedVehicle(Vehicle):
            """A kinematic vehicle that holds the `action` dict the closed loop writes."""

        _COMMANDED_CLS = CommandedVehicle
    return _COMMANDED_CLS


def install_commanded_ego(env: Any) -> Any:
    """Replace the ego by a plain kinematic `Vehicle` (same state) that holds whatever `action` dict it is given.

    Like `install_rule_based_ego`, this keeps the env's discrete action type and drives it with
    `env.step(None)`; the closed loop writes `vehicle.action = command.to_highway_action()` before each step.
    (highway-env's `ContinuousAction` is not usable here: merge-v1's reward breaks on array actions.)
    """
    new = _commanded_vehicle_class().create_from(env.unwrapped.vehicle)
    new.action = {"acceleration": 0.0, "steering": 0.0}
    new.color = EGO_COLOR  # (as the data's ego: frames of a rendered episode look like the training frames)
    return replace_ego(env, new)


def make_episode_env(scenario: str, seed: int, rule_based: bool, render: bool = False) -> Any:
    """The env of one episode: rule-based ego for the expert, a commanded kinematic ego otherwise.

    Both start from the bit-identical state of `make_env(scenario, seed)`. `render`: `env.render()` gives the
    frame `drivecode data --render` writes for the same state (same `make_env` camera and size, same ego colour).
    """
    from ..data.highway import make_env

    env = make_env(scenario, seed, render=render, rule_based_ego=rule_based)
    if not rule_based:
        install_commanded_ego(env)
    skip_observations(env)  # the loop reads the simulator state directly
    return env


def route_length(u: Any, settings: EpisodeSettings) -> float:
    """Route length (m) for the env's current ego start."""
    dt = 1.0 / u.config["policy_frequency"]
    available = farthest_lane_end_x(u) - ROAD_END_MARGIN_M - float(u.vehicle.position[0])
    return float(max(1.0, min(settings.route_speed * settings.n_steps * dt, available)))


def comfort_metrics(speeds: Sequence[float], headings: Sequence[float], dt: float) -> tuple[float, float]:
    """`(mean |jerk|, comfortable fraction)` from speeds and headings sampled every `dt` (NaN if < 3 samples).

    A step `k` (with jerk defined) is comfortable when every quantity of `COMFORT_LIMITS` holds there.
    """
    v = np.asarray(speeds, dtype=float)
    h = np.asarray(headings, dtype=float)
    if v.size < 3:
        return math.nan, math.nan
    accel = np.diff(v) / dt  # (K-1,)
    jerk = np.diff(accel) / dt  # (K-2,)
    yaw = ((np.diff(h) + math.pi) % (2 * math.pi) - math.pi) / dt  # (K-1,)
    lat = 0.5 * (v[1:] + v[:-1]) * yaw
    lim = COMFORT_LIMITS
    ok = (
        (np.abs(jerk) <= lim["jerk"])
        & (np.abs(lat[1:]) <= lim["lateral_accel"])
        & (np.abs(yaw[1:]) <= lim["yaw_rate"])
        & (accel[1:] >= lim["accel_min"])
        & (accel[1:] <= lim["accel_max"])
    )
    return float(np.mean(np.abs(jerk))), float(np.mean(ok))


def _off_road(vehicle: Any) -> bool:
    lane = getattr(vehicle, "lane", None)
    if lane is None:
        return True
    return not lane.on_lane(vehicle.position, margin=OFF_ROAD_MARGIN_M)


# --------------------------------------------------------------------------------------------------------------
# One episode
# --------------------------------------------------------------------------------------------------------------


class _Episode:
    """The state of one running episode: its env, tracker and everything measured so far.

    `run_episode` (one episode) and `_run_lock_step` (several episodes of one policy side by side) share it, so
    both measure the same thing: the policy decides, `apply` steps the env and checks the end conditions.
    """

    def __init__(
        self, policy: Policy, scenario: str, seed: int, settings: EpisodeSettings, keep_answers: int
    ) -> None:
        from ..data.highway import DrivingStateTracker

        self.policy, self.scenario, self.seed = policy, scenario, seed
        self.settings, self.keep_answers = settings, keep_answers
        # A model trained on rendered frames gets one per prompt, after the prompt's `<image>` line (`frames`).
        frames = bool(getattr(policy, "frames", False))
        self.env = make_episode_env(scenario, seed, rule_based=policy.rule_based, render=frames)
        try:
            u = self.env.unwrapped
            self.dt = 1.0 / u.config["policy_frequency"]
            self.ego = ego = u.vehicle
            self.tracker = DrivingStateTracker(image=frames)
            self.tracker.reset(self.env)
            self.start_x = float(ego.position[0])
            self.length = route_length(u, settings)
        except BaseException:
            self.env.close()
            raise
        self.speeds, self.headings = [float(ego.speed)], [float(ego.heading)]
        self.trajectory = [[round(float(ego.position[0]), 2), round(float(ego.position[1]), 2)]]
        self.latencies: list[float] = []
        self.batch_sizes: list[int] = []
        self.reasons: list[str] = []
        self.answers: list[str] = []
        self.collisions = self.off_road = self.fallbacks = 0
        self.slow_steps, self.stalled = 0, False
        self.end_reason = "timeout"
        self.steps = 0
        self.done = False

    def apply(self, decision: Any) -> bool:
        """Hold `decision`'s command for one policy step, record it, and return whether the episode ended."""
        ego = self.ego
        if decision.command is not None:
            ego.action = decision.command.to_highway_action()
            if decision.command.fallback:
                self.fallbacks += 1
                if len(self.reasons) < 5:
                    self.reasons.append(decision.command.reason or "")
        if decision.latency_ms is not None:
            self.latencies.append(decision.latency_ms)
            self.batch_sizes.append(int(getattr(decision, "batch_size", 1)))
        if decision.text is not None and len(self.answers) < self.keep_answers:
            self.answers.append(decision.text)
        self.env.step(None)
        self.tracker.update(self.env)
        self.steps += 1
        self.speeds.append(float(ego.speed))
        self.headings.append(float(ego.heading))
        self.trajectory.append([round(float(ego.position[0]), 2), round(float(ego.position[1]), 2)])
        if ego.crashed:
            self.collisions += 1
            self.end_reason = "collision"
        elif _off_road(ego):
            self.off_road += 1
            self.end_reason = "off_road"
        elif float(ego.position[0]) - self.start_x >= self.length:
            self.end_reason = "route_completed"
        else:
            self.slow_steps = self.slow_steps + 1 if abs(float(ego.speed)) < STALL_SPEED else 0
            if self.slow_steps * self.dt >= STALL_SECONDS:
                self.stalled, self.end_reason = True, "stalled"
        self.done = self.end_reason != "timeout" or self.steps >= self.settings.n_steps
        return self.done

    def result(self) -> EpisodeResult:
        ego = self.ego
        progress = float(ego.position[0]) - self.start_x
        completion = float(min(1.0, max(0.0, progress / self.length)))
        if self.end_reason == "route_completed":
            completion = 1.0
        p = INFRACTION_PENALTIES
        penalty = (
            p["collision"] ** self.collisions
            * p["off_road"] ** self.off_road
            * p["fallback"] ** self.fallbacks
        )
        jerk, comfort = comfort_metrics(self.speeds, self.headings, self.dt)
        speeds = self.speeds
        return EpisodeResult(
            policy=self.policy.name,
            scenario=self.scenario,
            seed=self.seed,
            steps=self.steps,
            end_reason=self.end_reason,
            route_length=self.length,
            progress=progress,
            route_completion=completion,
            collisions=self.collisions,
            off_road=self.off_road,
            fallbacks=self.fallbacks,
            stalled=self.stalled,
            infraction_penalty=float(penalty),
            driving_score=float(completion * penalty),
            success=bool(
                completion >= 1.0 and self.collisions == 0 and self.off_road == 0 and self.fallbacks == 0
            ),
            mean_speed=float(np.mean(speeds[1:])) if len(speeds) > 1 else float(speeds[0]),
            jerk=jerk,
            comfort=comfort,
            latencies_ms=[round(v, 3) for v in self.latencies],
            trajectory=self.trajectory,
            fallback_reasons=self.reasons,
            example_answers=self.answers,
            batch_sizes=self.batch_sizes,
        )


def run_episode(
    policy: Policy,
    scenario: str,
    seed: int,
    settings: EpisodeSettings | None = None,
    keep_answers: int = 2,
) -> EpisodeResult:
    """Drive one episode with `policy` and measure it.

    Args:
        policy (`Policy`): the driver.
        scenario (`str`): a key of `drivecode_hf.data.highway.SCENARIOS`.
        seed (`int`): env seed (the same seed gives every policy the same start and traffic).
        settings (`EpisodeSettings`, *optional*): episode length and route.
        keep_answers (`int`, *optional*, defaults to 2): generated answers kept as examples.
    """
    episode = _Episode(policy, scenario, seed, settings or EpisodeSettings(), keep_answers)
    try:
        policy.reset(episode.env)
        while not episode.apply(policy.act(episode.env, episode.tracker)):
            pass
    finally:
        episode.env.close()
    return episode.result()


def run_episodes_lock_step(
    policy: Policy,
    jobs: Sequence[tuple[str, int]],
    settings: EpisodeSettings | None = None,
    keep_answers: int = 2,
    on_done: Any = None,
) -> list[EpisodeResult]:
    """Drive several episodes of one policy side by side, one env each: one `act_batch` call per policy step.

    At every step the live episodes' prompts go to `policy.act_batch(envs, trackers)` together (a model policy
    answers them in one batched `generate`); an episode that ends drops out of the batch. Each episode is the
    same as `run_episode(policy, scenario, seed, settings)` would drive it (the policy keeps one controller state
    per env), so the results only differ in latency.

    Args:
        policy (`Policy`): a policy with `act_batch` and `reset_batch` (`AnswerPolicy`, `ModelPolicy`).
        jobs (`Sequence[tuple[str, int]]`): `(scenario, seed)` of every episode.
        settings (`EpisodeSettings`, *optional*): episode length and route.
        keep_answers (`int`, *optional*, defaults to 2): generated answers kept per episode.
        on_done (`Callable[[EpisodeResult], None]`, *optional*): called as each episode ends (progress).

    Returns:
        The `EpisodeResult`s in the order of `jobs`.
    """
    if not (hasattr(policy, "act_batch") and hasattr(policy, "reset_batch")):
        raise TypeError(
            f"run_episodes_lock_step: policy {policy.name!r} ({type(policy).__name__}) has no act_batch/reset_batch"
        )
    settings = settings or EpisodeSettings()
    episodes: list[_Episode] = []
    results: dict[int, EpisodeResult] = {}
    try:
        for scenario, seed in jobs:
            episodes.append(_Episode(policy, scenario, seed, settings, keep_answers))
        policy.reset_batch([ep.env for ep in episodes])
        live = list(range(len(episodes)))
        while live:
            decisions = policy.act_batch([episodes[i].env for i in live], [episodes[i].tracker for i in live])
            if len(decisions) != len(live):
                raise RuntimeError(
                    f"run_episodes_lock_step: {policy.name!r}.act_batch returned {len(decisions)} steps for "
                    f"{len(live)} episodes"
                )
            still = []
            for i, decision in zip(live, decisions):
                if episodes[i].apply(decision):
                    episodes[i].env.close()
                    results[i] = episodes[i].result()
                    if on_done is not None:
                        on_done(results[i])
                else:
                    still.append(i)
            live = still
    finally:
        for ep in episodes:
            if not ep.done:
                ep.env.close()
    return [results[i] for i in range(len(episodes))]


# --------------------------------------------------------------------------------------------------------------
# Aggregation
# --------------------------------------------------------------------------------------------------------------


def seed_grid(episodes: Sequence[EpisodeResult], values: Sequence[float]) -> np.ndarray:
    """`values` (one per episode) as a `(training seeds, episodes)` array for `seeds_bootstrap_ci`.

    An episode is its `(scenario, seed)`: every training seed of an arm drives the same ones (the `train_seed`
    attribute the main job sets; 0 when absent), so a column holds each seed's result on it, NaN where a seed did
    not drive it. Resampling columns keeps them together: one draw of the episodes, not one per training seed.
    """
    rows: dict[Any, int] = {}
    columns: dict[tuple, int] = {}
    repeats: dict[tuple, int] = {}
    cells = []
    for e in episodes:
        train_seed = getattr(e, "train_seed", 0)
        key = (train_seed, e.scenario, e.seed)
        repeats[key] = repeats.get(key, -1) + 1  # the same episode driven twice by one seed: two columns
        cells.append(
            (
                rows.setdefault(train_seed, len(rows)),
                columns.setdefault((*key[1:], repeats[key]), len(columns)),
            )
        )
    grid = np.full((len(rows), len(columns)), np.nan)
    for (row, column), value in zip(cells, values):
        grid[row, column] = value
    return grid


def _episode_values(episodes: Sequence[EpisodeResult], key: str) -> np.ndarray:
    if key == "collision":
        vals = [float(e.collisions > 0) for e in episodes]
    elif key == "off_road":
        vals = [float(e.off_road > 0) for e in episodes]
    elif key == "success":
        vals = [float(e.success) for e in episodes]
    elif key == "fallback_rate":
        vals = [e.fallback_rate for e in episodes]
    else:
        vals = [float(getattr(e, key)) for e in episodes]
    return np.asarray(vals, dtype=float)


def summarize(episodes: Sequence[EpisodeResult], n_bootstrap: int = 1000, seed: int = 0) -> dict:
    """Means over episodes with 95% percentile-bootstrap CIs (`<metric>_ci`), plus pooled per-step latency.

    `collision`, `off_road`, `success` are the fractions of episodes with that event; `fallback_rate` is the mean
    per-episode fraction of steps that fell back. Episodes of several training seeds (their `train_seed`): each
    mean is the mean of the seeds' means, and the CIs resample `(scenario, seed)`, each with all its training
    seeds' results (`seed_grid`).
    """
    out: dict[str, Any] = {"n_episodes": len(episodes), "n_steps": int(sum(e.steps for e in episodes))}
    for key in SUMMARY_METRICS:
        grid = seed_grid(episodes, _episode_values(episodes, key))
        out[key] = seeds_statistic(grid)  # the mean of the training seeds' means (one seed: the mean)
        out[f"{key}_ci"] = seeds_bootstrap_ci(grid, n_bootstrap=n_bootstrap, seed=seed)
    out["collisions_total"] = int(sum(e.collisions for e in episodes))
    out["fallbacks_total"] = int(sum(e.fallbacks for e in episodes))
    lat = np.asarray([v for e in episodes for v in e.latencies_ms], dtype=float)
    out["latency_ms_median"] = float(np.median(lat)) if lat.size else None
    out["latency_ms_p90"] = float(np.percentile(lat, 90)) if lat.size else None
    out["latency_ms_mean"] = float(lat.mean()) if lat.size else None
    # A batched step's wall time served `batch_size` answers: the compute per answer is the share.
    per_answer = np.asarray(
        [v / b for e in episodes for v, b in zip(e.latencies_ms, e.batch_sizes or [1] * len(e.latencies_ms))],
        dtype=float,
    )
    out["latency_ms_per_answer_median"] = float(np.median(per_answer)) if per_answer.size else None
    out["end_reasons"] = {
        r: sum(1 for e in episodes if e.end_reason == r) for r in sorted({e.end_reason for e in episodes})
    }
    return out


def drive_episodes(
    policies: Sequence[Policy],
    scenarios: Sequence[str],
    n_episodes: int,
    seed: int = 10_000,
    settings: EpisodeSettings | None = None,
    progress: bool = True,
    batch_episodes: bool = True,
) -> list[EpisodeResult]:
    """Every policy on every scenario, episode `e` with env seed `seed + e` (identical for all policies): the
    per-episode results, ordered by scenario, then policy, then episode (see `run_comparison`)."""
    from tqdm.auto import tqdm

    settings = settings or EpisodeSettings()
    scenarios = check_scenarios(scenarios, "drive_episodes")
    if n_episodes < 1:
        raise ValueError(f"drive_episodes: n_episodes must be >= 1, got {n_episodes}")
    names = [p.name for p in policies]
    if len(set(names)) != len(names):
        raise ValueError(f"drive_episodes: policy names must be unique, got {names}")
    total = len(policies) * len(scenarios) * n_episodes
    bar = tqdm(total=total, desc="closed-loop episodes", unit="ep", disable=not progress)

    def done(result: EpisodeResult) -> None:
        bar.update(1)
        bar.set_postfix_str(
            f"{result.policy}/{result.scenario}: DS {result.driving_score:.2f} ({result.end_reason})"
        )

    by_key: dict[tuple[str, str, int], EpisodeResult] = {}
    jobs = [(scenario, seed + e) for scenario in scenarios for e in range(n_episodes)]
    for policy in policies:
        if batch_episodes and hasattr(policy, "act_batch") and hasattr(policy, "reset_batch"):
            mine = run_episodes_lock_step(policy, jobs, settings, on_done=done)
        else:
            mine = []
            for scenario, episode_seed in jobs:
                mine.append(run_episode(policy, scenario, episode_seed, settings))
                done(mine[-1])
        for (scenario, episode_seed), result in zip(jobs, mine):
            by_key[(scenario, policy.name, episode_seed)] = result
    bar.close()
    # Same order as always: scenario, then policy, then episode.
    return [by_key[(s, p.name, seed + e)] for s in scenarios for p in policies for e in range(n_episodes)]


def _check_in_distribution(in_distribution: Sequence[str], where: str) -> tuple[str, ...]:
    """`in_distribution` as a tuple of scenario names (empty: every scenario out of distribution), or a ValueError.

    (A bare string was read as a substring test, so `in_distribution="merge3"` put `merge` in distribution too; a
    misspelt name made every scenario out of distribution without a word. `drivecode drive` checks its names.)
    """
    if isinstance(in_distribution, (str, bytes)):
        raise ValueError(
            f"{where}: in_distribution must be a sequence of scenario names, got the string "
            f"{in_distribution!r}; write [{in_distribution!r}] for one scenario"
        )
    in_distribution = tuple(in_distribution)
    if in_distribution:
        check_scenarios(in_distribution, f"{where}: in_distribution")
    return in_distribution


def run_comparison(
    policies: Sequence[Policy],
    scenarios: Sequence[str],
    n_episodes: int,
    seed: int = 10_000,
    settings: EpisodeSettings | None = None,
    in_distribution: Sequence[str] = IN_DISTRIBUTION,
    n_bootstrap: int = 1000,
    progress: bool = True,
    batch_episodes: bool = True,
) -> tuple[dict, list[EpisodeResult]]:
    """Every policy on every scenario, episode `e` with env seed `seed + e` (identical for all policies).

    With `batch_episodes` (the default), a policy that has `act_batch` (every model arm) drives all its episodes
    of all scenarios side by side (`run_episodes_lock_step`: one batched `generate` per policy step); the
    others run one episode after the other. The episodes and every metric are those of the sequential run
    (`batch_episodes=False`); only latency differs: a batched step's `latency_ms` is the wall time of the
    whole batch, and `latency_ms_per_answer_median` divides it by the batch size.

    Returns:
        `(results, episodes)`: `results["policies"][name]` is the summary over all episodes, with
        `"in_distribution"`, `"out_of_distribution"` and `"scenarios"` sub-summaries; `episodes` are the raw
        per-episode results (`drive_episodes`).
    """
    settings = settings or EpisodeSettings()
    in_distribution = _check_in_distribution(in_distribution, "run_comparison")
    names = [p.name for p in policies]
    start = time.perf_counter()
    episodes = drive_episodes(policies, scenarios, n_episodes, seed, settings, progress, batch_episodes)
    results: dict[str, Any] = {"policies": {}}
    for name in names:
        mine = [e for e in episodes if e.policy == name]
        summary = summarize(mine, n_bootstrap=n_bootstrap, seed=0)
        ind = [e for e in mine if e.scenario in in_distribution]
        ood = [e for e in mine if e.scenario not in in_distribution]
        summary["in_distribution"] = summarize(ind, n_bootstrap, 0) if ind else None
        summary["out_of_distribution"] = summarize(ood, n_bootstrap, 0) if ood else None
        summary["scenarios"] = {
            s: summarize([e for e in mine if e.scenario == s], n_bootstrap, 0) for s in scenarios
        }
        results["policies"][name] = summary
    results["settings"] = {
        "scenarios": list(scenarios),
        "in_distribution": [s for s in scenarios if s in in_distribution],
        "out_of_distribution": [s for s in scenarios if s not in in_distribution],
        "n_episodes": n_episodes,
        "seeds": [seed + e for e in range(n_episodes)],
        **asdict(settings),
        "infraction_penalties": INFRACTION_PENALTIES,
        "comfort_limits": COMFORT_LIMITS,
        "n_bootstrap": n_bootstrap,
        "batch_episodes": bool(batch_episodes),
        "seconds": time.perf_counter() - start,
    }
    return results, episodes


ANCHORS = ("expert", "expert-plan", "constant")
"""The reference policies `drive_arms` can add next to the model arms (see `make_anchor`)."""


def make_anchor(name: str, controller: Any = None) -> Policy:
    """The anchor policy `name` (one of `ANCHORS`) with the model arms' controller settings."""
    from .policies import ConstantSpeedPolicy, ExpertPlanPolicy, ExpertPolicy

    if name == "expert":
        return ExpertPolicy()
    if name == "expert-plan":
        return ExpertPlanPolicy(controller)
    if name == "constant":
        return ConstantSpeedPolicy(controller)
    raise ValueError(f"make_anchor: unknown anchor {name!r}; expected one of {list(ANCHORS)}")


def drive_arms(
    arm_dirs: Mapping[str, str | Path],
    scenarios: Sequence[str] = IN_DISTRIBUTION + OUT_OF_DISTRIBUTION,
    n_episodes: int = 3,
    seed: int = 10_000,
    settings: EpisodeSettings | None = None,
    anchors: bool | Sequence[str] = True,
    progress: bool = True,
    *,
    in_distribution: Sequence[str] = IN_DISTRIBUTION,
    controller: Any = None,
    max_new_tokens: int = 200,
    stop_early: bool = True,
    batch_episodes: bool = True,
    n_bootstrap: int = 1000,
    device: str | None = None,
    dtype: Any = None,
    frames: bool | None = None,
) -> tuple[dict, list[EpisodeResult]]:
    """Drive saved model arms and the anchors on the same episodes: the closed loop in one call.

    Loads every folder of `arm_dirs` with `load_model_policy` (each arm's episodes in lock step, answers stopped
    once the controller's fields are complete), adds the anchors and runs `run_comparison`.

    Args:
        arm_dirs (`Mapping[str, Path]`): arm name -> folder with a saved model and processor.
        scenarios (`Sequence[str]`, *optional*): defaults to in-distribution + out-of-distribution.
        n_episodes (`int`, *optional*, defaults to 3): episodes per scenario and policy (seeds `seed + e`).
        seed (`int`, *optional*, defaults to 10000): env seed of episode 0.
        settings (`EpisodeSettings`, *optional*): episode length and route.
        anchors (`bool` or `Sequence[str]`, *optional*, defaults to `True`): `True` adds `expert` and `constant`
            (the cheap anchors), `False` none, or a list of names from `ANCHORS` (e.g. with `"expert-plan"`).
        progress (`bool`, *optional*, defaults to `True`): a progress bar over episodes.
        in_distribution (`Sequence[str]`, *optional*): scenarios counted as in distribution.
        controller (`ControllerConfig`, *optional*): controller of the arms and the controlled anchors.
        max_new_tokens (`int`, *optional*, defaults to 200): generation budget per answer.
        stop_early (`bool`, *optional*, defaults to `True`): see `ModelPolicy`.
        batch_episodes (`bool`, *optional*, defaults to `True`): see `run_comparison`.
        n_bootstrap (`int`, *optional*, defaults to 1000): bootstrap resamples of the CIs.
        device (`str`, *optional*), dtype (`str` or `torch.dtype`, *optional*): where and in which dtype the arms'
            models run (see `load_model_policy`).
        frames (`bool`, *optional*): a rendered frame with every prompt (`None`: for the arms trained on
            `drivecode data --render` frames; see `load_model_policy`).

    Returns:
        `(results, episodes)` as `run_comparison`, with `results["policies"][arm]["mean_decode_steps"]`
        (generated tokens per answer), `["frames"]` (whether its prompts had frames) and `["device"]`, `["dtype"]`,
        `["number_path_dtype"]` (what the arm ran in, `pretrained_base.ran_in`), `results["controller"]` and
        `results["checkpoints"]`.
    """
    from .controller import ControllerConfig
    from .policies import ModelPolicy, load_model_policy

    controller = controller or ControllerConfig()
    scenarios = check_scenarios(scenarios, "drive_arms")
    if isinstance(
        anchors, (str, bytes)
    ):  # (read letter by letter: "unknown anchor 'e'", after the arms loaded)
        raise ValueError(
            f"drive_arms: anchors must be True, False or a sequence of names, got the string {anchors!r}; "
            f"write [{anchors!r}] for one anchor"
        )
    names = ("expert", "constant") if anchors is True else () if anchors is False else tuple(anchors)
    unknown = [name for name in names if name not in ANCHORS]
    repeated = sorted({name for name in names if names.count(name) > 1})
    if unknown:  # before any arm loads
        raise ValueError(f"drive_arms: unknown anchors {unknown}; expected names from {list(ANCHORS)}")
    if repeated:
        raise ValueError(f"drive_arms: anchors {repeated} given more than once")
    in_distribution = _check_in_distribution(in_distribution, "drive_arms")  # before any arm loads
    clash = sorted(set(names) & set(arm_dirs))
    if clash:
        raise ValueError(f"drive_arms: arm names {clash} clash with the anchors {list(names)}")
    policies: list[Policy] = [
        load_model_policy(
            folder,
            name,
            controller,
            max_new_tokens=max_new_tokens,
            stop_early=stop_early,
            device=device,
            dtype=dtype,
            frames=frames,
        )
        for name, folder in arm_dirs.items()
    ]
    policies += [make_anchor(name, controller) for name in names]
    results, episodes = run_comparison(
        policies,
        scenarios,
        n_episodes,
        seed=seed,
        settings=settings,
        in_distribution=in_distribution,
        n_bootstrap=n_bootstrap,
        progress=progress,
        batch_episodes=batch_episodes,
    )
    from ..pretrained_base import ran_in

    for policy in policies:
        steps = getattr(policy, "decode_steps", None)
        if steps:  # generated tokens per answer: the load-independent part of the latency
            results["policies"][policy.name]["mean_decode_steps"] = sum(steps) / len(steps)
        if policy.name in arm_dirs:
            results["policies"][policy.name]["frames"] = policy.frames
        if isinstance(policy, ModelPolicy):  # (a bfloat16 arm's scores and latency are not a float32 one's)
            results["policies"][policy.name].update(ran_in(policy.model))
    results["settings"].update(max_new_tokens=max_new_tokens, stop_early=bool(stop_early))
    results["controller"] = controller.to_dict()
    results["checkpoints"] = {name: str(folder) for name, folder in arm_dirs.items()}
    return results, episodes


_SAME_EPISODES = (
    "scenarios",
    "in_distribution",
    "out_of_distribution",
    "n_episodes",
    "seeds",
    "n_steps",
    "route_speed",
)


def combine_comparisons(
    parts: Sequence[tuple[dict, Sequence[EpisodeResult]]],
) -> tuple[dict, list[EpisodeResult]]:
    """Join `run_comparison` / `drive_arms` outputs of different policies on the same episodes into one.

    For running arms in parallel processes (e.g. `drive_arms({arm: folder}, anchors=False)` in each arm's worker
    and `drive_arms({}, anchors=True)` once): the result is what one call with all policies returns, with
    `settings["seconds"]` the sum of the parts' and `settings["seconds_parts"]` each part's.

    Raises:
        ValueError: when the parts drove different episodes (scenarios, seeds, settings), share a policy name,
            or used different controllers.
    """
    if not parts:
        raise ValueError("combine_comparisons: no parts given")
    first = parts[0][0]
    results: dict[str, Any] = {"policies": {}, "settings": dict(first["settings"])}
    episodes: list[EpisodeResult] = []
    for k, (part, eps) in enumerate(parts):
        diff = [key for key in _SAME_EPISODES if part["settings"].get(key) != first["settings"].get(key)]
        if diff:
            raise ValueError(
                f"combine_comparisons: part {k} drove other episodes than part 0 (differs in {diff})"
            )
        clash = sorted(set(part["policies"]) & set(results["policies"]))
        if clash:
            raise ValueError(f"combine_comparisons: part {k} repeats the policies {clash}")
        if "controller" in part:
            if results.setdefault("controller", part["controller"]) != part["controller"]:
                raise ValueError(
                    f"combine_comparisons: part {k} used another controller than an earlier part"
                )
        results["policies"].update(part["policies"])
        results.setdefault("checkpoints", {}).update(part.get("checkpoints", {}))
        episodes.extend(eps)
    results["settings"]["seconds_parts"] = [
        float(part["settings"].get("seconds", math.nan)) for part, _ in parts
    ]
    results["settings"]["seconds"] = float(sum(results["settings"]["seconds_parts"]))
    rank = {name: k for k, name in enumerate(results["policies"])}
    scen = {name: k for k, name in enumerate(first["settings"]["scenarios"])}
    episodes.sort(key=lambda e: (scen[e.scenario], rank[e.policy], e.seed))
    return results, episodes


# --------------------------------------------------------------------------------------------------------------
# Reporting
# --------------------------------------------------------------------------------------------------------------


def _fmt(v: Any, digits: int = 2) -> str:
    return fmt(v, digits, missing="–")


def _with_ci(summary: dict, key: str, digits: int = 2) -> str:
    # Brackets always, `[–, –]` without an interval: the table's columns stay aligned.
    return with_ci(summary[key], summary.get(f"{key}_ci", (None, None)), digits, missing="–", always=True)


def results_markdown(results: dict) -> str:
    """One row per policy and split (all / in-distribution / out-of-distribution), 95% CIs in brackets."""
    head = (
        "| policy | split | episodes | driving score | route completion | collision | success | fallback "
        "| speed (m/s) | jerk (m/s³) | comfort | latency ms (median / p90) |\n"
        "|---|---|---|---|---|---|---|---|---|---|---|---|\n"
    )
    rows = []
    for name, summary in results["policies"].items():
        for split, s in (
            ("all", summary),
            ("in-dist.", summary.get("in_distribution")),
            ("out-of-dist.", summary.get("out_of_distribution")),
        ):
            if not s:
                continue
            lat = (
                "–"
                if s.get("latency_ms_median") is None
                else f"{s['latency_ms_median']:.0f} / {s['latency_ms_p90']:.0f}"
            )
            rows.append(
                f"| {name} | {split} | {s['n_episodes']} | {_with_ci(s, 'driving_score')} | "
                f"{_with_ci(s, 'route_completion')} | {_fmt(s['collision'])} | {_fmt(s['success'])} | "
                f"{_fmt(s['fallback_rate'])} | {_fmt(s['mean_speed'], 1)} | {_fmt(s['jerk'])} | "
                f"{_fmt(s['comfort'])} | {lat} |"
            )
    scen = results["settings"]
    note = (
        f"\nScenarios: in-distribution {scen['in_distribution']}, out-of-distribution "
        f"{scen['out_of_distribution']}; seeds {scen['seeds'][0]}..{scen['seeds'][-1]} for every policy; "
        f"{scen['n_steps']} policy steps (0.5 s) at most, route speed {scen['route_speed']} m/s. "
        "collision / success: fraction of episodes; fallback: fraction of an episode's steps, averaged over "
        "episodes."
    )
    ran = {name: s for name, s in results["policies"].items() if s.get("dtype")}
    if ran:  # (`drive_arms` records it for each model arm; `--dtype auto` is each checkpoint's own)
        note += (
            " Model arms ran "
            + "; ".join(
                f"{name} on {s['device']} in {s['dtype']} (number path {s['number_path_dtype']})"
                for name, s in ran.items()
            )
            + "."
        )
    if scen.get("batch_episodes"):
        note += (
            " Latency: wall time of a policy step of a model arm's episodes driven in lock step (one batched "
            "generate for all live episodes), i.e. what each episode waited; `latency_ms_per_answer_median` in "
            "results.json divides by the batch size."
        )
    note += "\n"
    return head + "\n".join(rows) + "\n" + note


def _lane_polylines(u: Any) -> list[np.ndarray]:
    lines = []
    for tos in u.road.network.graph.values():
        for lanes in tos.values():
            for lane in lanes:
                # The whole lane, every ~5 m (a 10 km highway lane had been cut at 2 km: an episode driven past
                # x = 2000 m was drawn over no lanes); `plot_episodes` keeps the part it shows.
                length = float(lane.length)
                s = np.linspace(0.0, length, max(2, int(length // 5)))
                for side in (-0.5, 0.5):
                    pts = np.array([lane.position(x, side * lane.width_at(x)) for x in s])
                    lines.append(pts)
    return lines


def plot_episodes(
    path: str | Path,
    episodes: Sequence[EpisodeResult],
    seed: int | None = None,
    policies: Sequence[str] | None = None,
    note: str | None = None,
) -> Path | None:
    """The ego trajectory of every policy over the road, one panel per scenario (episode `seed`).

    World y points to the driver's right, so the y axis is inverted (lane 1, the leftmost, is at the top).
    Returns `None` when matplotlib is missing or nothing is left to draw.

    Args:
        path (`str` or `Path`): the PNG to write.
        episodes (`Sequence[EpisodeResult]`): e.g. `run_comparison`'s or `drive_arms`' episodes.
        seed (`int`, *optional*): the episode drawn (default: the first episode's seed).
        policies (`Sequence[str]`, *optional*): only these policies, in this order (default: all).
        note (`str`, *optional*): a line above the panels, e.g. which of several training seeds is drawn.
    """
    if policies is not None:
        rank = {name: k for k, name in enumerate(policies)}
        episodes = sorted((e for e in episodes if e.policy in rank), key=lambda e: rank[e.policy])
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return None
    path = Path(path)
    if not episodes:
        return None
    seed = episodes[0].seed if seed is None else seed
    scenarios = list(dict.fromkeys(e.scenario for e in episodes))
    fig, axes = plt.subplots(len(scenarios), 1, figsize=(13, 2.4 * len(scenarios)), squeeze=False)
    for ax, scenario in zip(axes[:, 0], scenarios):
        chosen = [e for e in episodes if e.scenario == scenario and e.seed == seed]
        env = make_episode_env(scenario, seed, rule_based=True)
        u = env.unwrapped
        xs = [p[0] for e in chosen for p in e.trajectory]
        x_lo, x_hi = (min(xs) - 20, max(xs) + 20) if xs else (0, 500)
        for line in _lane_polylines(u):
            keep = (line[:, 0] >= x_lo) & (line[:, 0] <= x_hi)
            if keep.any():
                ax.plot(line[keep, 0], line[keep, 1], color="0.75", lw=0.8, zorder=1)
        for v in u.road.vehicles:
            if v is not u.vehicle and x_lo <= v.position[0] <= x_hi:
                ax.plot(v.position[0], v.position[1], "s", color="0.55", ms=3, zorder=2)
        env.close()
        for k, e in enumerate(chosen):
            t = np.asarray(e.trajectory)
            # Policies often drive the same line: each later one thinner and dashed, so none hides another.
            (line,) = ax.plot(
                t[:, 0],
                t[:, 1],
                lw=1.0 + 0.6 * (len(chosen) - 1 - k),
                ls=("-", "--", "-.", ":")[k % 4],
                zorder=3,
                label=f"{e.policy} (DS {e.driving_score:.2f}, {e.end_reason})",
            )
            if e.collisions or e.off_road:
                ax.plot(t[-1, 0], t[-1, 1], "x", color=line.get_color(), ms=10, mew=2.5, zorder=4)
        if chosen:
            t0 = np.asarray(chosen[0].trajectory[0])
            ax.plot(t0[0], t0[1], "o", color="k", ms=5, zorder=4)
        ax.set_xlim(x_lo, x_hi)
        ax.invert_yaxis()
        ax.set_title(
            f"{scenario}, seed {seed}: ego trajectories (grey squares: other cars at the start; x: crash or off road)",
            fontsize=9,
        )
        ax.set_xlabel("world x (m)")
        ax.set_ylabel("y (m, right)")
        ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0)
    if note:
        fig.suptitle(note, fontsize=10)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_latency(path: str | Path, episodes: Sequence[EpisodeResult]) -> Path | None:
    """Box plot of the per-step inference latency of every policy that has one (ms)."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return None
    names = [
        n
        for n in dict.fromkeys(e.policy for e in episodes)
        if any(e.latencies_ms for e in episodes if e.policy == n)
    ]
    if not names:
        return None
    data = [[v for e in episodes if e.policy == n for v in e.latencies_ms] for n in names]
    fig, ax = plt.subplots(figsize=(5, 3))
    ax.boxplot(data, showfliers=False)
    ax.set_xticks(range(1, len(names) + 1), names)
    ax.set_ylabel("ms per policy step")
    ax.set_title("per-step inference latency (prompt -> parsed answer)", fontsize=9)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def episodes_from_results(results: dict) -> list[EpisodeResult]:
    """The `EpisodeResult`s stored in a `results.json` payload (e.g. to redraw the pictures)."""
    names = {f.name for f in fields(EpisodeResult)}
    floats = {f.name for f in fields(EpisodeResult) if f.type in ("float", float)}  # NaN is stored as null
    return [
        EpisodeResult(
            **{k: math.nan if v is None and k in floats else v for k, v in row.items() if k in names}
        )
        for row in results["episodes"]
    ]


def write_results(
    out_dir: str | Path, results: dict, episodes: Sequence[EpisodeResult], plots: bool = True
) -> dict:
    """Write `results.json` (summaries + every episode), `results.md`, `episode.png`, `latency.png`; an earlier
    run's plot that this one does not draw is removed, so that no plot contradicts the new results.

    The plots are drawn into temporary files first and put in place only once `results.json` is written: an
    interruption or a failure while drawing leaves the earlier run's files as they were, and a plot that cannot be
    drawn (a `RuntimeWarning` names it) does not cost the results."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    payload = dict(results)
    payload["episodes"] = [e.to_dict() for e in episodes]
    files = {"results": str(out / "results.json"), "table": str(out / "results.md")}
    drawn: dict[str, Path] = {}  # final name -> the temporary file it was drawn into
    try:
        if plots:
            for key, name, draw in (
                ("episode_plot", "episode.png", plot_episodes),
                ("latency_plot", "latency.png", plot_latency),
            ):
                tmp = draw_staged(out, name, lambda path, draw=draw: draw(path, episodes), "write_results")
                if tmp is not None:
                    drawn[name] = tmp
                files[key] = str(out / name) if tmp is not None else None
        payload["files"] = files
        write_text_atomic(
            out / "results.json", json.dumps(json_safe(payload), indent=1, default=float, allow_nan=False)
        )
        for name, tmp in drawn.items():
            os.replace(tmp, out / name)
        drawn.clear()
    finally:
        for tmp in drawn.values():
            tmp.unlink(missing_ok=True)
    for stale in ("episode.png", "latency.png"):
        if stale not in {Path(f).name for f in files.values() if f}:
            (out / stale).unlink(missing_ok=True)
    write_text_atomic(out / "results.md", results_markdown(results))
    return files
