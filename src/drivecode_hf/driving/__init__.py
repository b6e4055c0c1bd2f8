"""Closed-loop driving in highway-env: a trained arm drives through a controller, scored like Bench2Drive.

`controller` (speed PID + pure pursuit + safe fallback), `policies` (model arms, rule-based expert,
constant-speed lane keeping), `closed_loop` (episodes, metrics, CIs, results.json, pictures), `cli`
(`drivecode drive`). See docs/driving.md. Needs the `sim` extra (highway-env) at run time only.
"""

from .closed_loop import (
    IN_DISTRIBUTION,
    INFRACTION_PENALTIES,
    OUT_OF_DISTRIBUTION,
    EpisodeResult,
    EpisodeSettings,
    drive_arms,
    plot_episodes,
    results_markdown,
    run_comparison,
    run_episode,
    run_episodes_lock_step,
    summarize,
    write_results,
)
from .controller import Command, ControllerConfig, DrivingController
from .policies import AnswerPolicy, ConstantSpeedPolicy, ExpertPolicy, ModelPolicy, Policy, load_model_policy

__all__ = [
    "IN_DISTRIBUTION",
    "INFRACTION_PENALTIES",
    "OUT_OF_DISTRIBUTION",
    "AnswerPolicy",
    "Command",
    "ConstantSpeedPolicy",
    "ControllerConfig",
    "DrivingController",
    "EpisodeResult",
    "EpisodeSettings",
    "ExpertPolicy",
    "ModelPolicy",
    "Policy",
    "drive_arms",
    "load_model_policy",
    "plot_episodes",
    "results_markdown",
    "run_comparison",
    "run_episode",
    "run_episodes_lock_step",
    "summarize",
    "write_results",
]
