"""The policies the closed loop compares: a language model (any arm), the rule-based expert, a lane keeper.

* `ModelPolicy`: at every policy step, the prompt is `DrivingStateTracker.prompt()` (the exact training
  prompt), fed through the processor the way `training.experiment.generate_answers` feeds a sample
  (`add_generation_prompt=True`, left padding), greedy number-aware generation, decoding with the generated
  numbers written back, `parse_answer`, then `DrivingController` (speed PID + pure pursuit). A failed parse, a
  non-finite number or a generation error gives the controller's safe fallback (counted by the runner).
* `AnswerPolicy`: the same path with the answer text supplied by a callable (tests, replaying answers).
* `ExpertPolicy`: the IDM/MOBIL ego that wrote the training data (upper anchor); the env drives it.
* `ExpertPlanPolicy`: the expert's own 3 s plan (rolled out on a copy of the scene) through the same
  controller: what a perfect model would achieve with this controller (diagnostic).
* `ConstantSpeedPolicy`: holds its initial speed with the PID and keeps its lane by pure pursuit on the lane's
  centre line; it never brakes for traffic (lower anchor).

A policy says whether it needs the rule-based ego (`rule_based`); the others drive a plain kinematic vehicle
through `Command.to_highway_action()`. Owns no metric and no episode loop (`closed_loop.py`).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ..evaluation.answers import ParsedAnswer, parse_answer
from .controller import Command, ControllerConfig, DrivingController, lane_keeping_point

__all__ = [
    "AnswerPolicy",
    "ConstantSpeedPolicy",
    "ExpertPlanPolicy",
    "ExpertPolicy",
    "ModelPolicy",
    "Policy",
    "PolicyStep",
    "load_model_policy",
]


@dataclass
class PolicyStep:
    """What a policy decided at one step.

    Args:
        command (`Command`, *optional*): the continuous command (`None` for the rule-based expert).
        latency_ms (`float`, *optional*): prompt -> parsed answer time (model policies only).
        text (`str`, *optional*): the generated answer.
        parsed (`ParsedAnswer`, *optional*): what `parse_answer` read.
    """

    command: Command | None = None
    latency_ms: float | None = None
    text: str | None = None
    parsed: ParsedAnswer | None = None

    @property
    def fallback(self) -> bool:
        return self.command is not None and self.command.fallback


class Policy:
    """Base class. `rule_based=True` means the env's IDM ego drives (`act` returns an empty step)."""

    name: str = "policy"
    rule_based: bool = False

    def reset(self, env: Any) -> None:
        """Called after the env is reset and the ego installed."""

    def act(self, env: Any, tracker: Any) -> PolicyStep:
        raise NotImplementedError


class ExpertPolicy(Policy):
    """The rule-based IDM/MOBIL ego of the training data (the simulator drives it)."""

    name = "expert"
    rule_based = True

    def act(self, env: Any, tracker: Any) -> PolicyStep:
        return PolicyStep()


class ConstantSpeedPolicy(Policy):
    """Keeps the initial speed and the current lane's centre; ignores traffic.

    Args:
        controller (`ControllerConfig`, *optional*): the same gains as the model policies.
    """

    name = "constant"

    def __init__(self, controller: ControllerConfig | None = None) -> None:
        self.controller = DrivingController(controller)
        self.speed = 0.0

    def reset(self, env: Any) -> None:
        self.controller.reset()
        self.speed = float(env.unwrapped.vehicle.speed)

    def act(self, env: Any, tracker: Any) -> PolicyStep:
        ego = env.unwrapped.vehicle
        c = self.controller
        point = lane_keeping_point(ego, c.lookahead(ego.speed))
        answer = ParsedAnswer(speed=self.speed, waypoints=[point], ok=True)
        return PolicyStep(command=c.command(answer, float(ego.speed), point))


class ExpertPlanPolicy(Policy):
    """The expert's *plan* driven through the controller: an upper bound for a model (diagnostic).

    At every step the scene is copied, the ego is replaced in the copy by an IDM/MOBIL vehicle (target speed: the
    expert's, i.e. the initial speed rounded to highway-env's target speeds 20/25/30 m/s) that drives 6 policy
    steps, and the answer a perfect model would write (speed one step ahead, 6 ego-frame waypoints) goes through
    the same `DrivingController` as the model arms. Its gap to `expert` is the controller's share of the error.

    Args:
        controller (`ControllerConfig`, *optional*): the same gains as the model policies.
    """

    name = "expert-plan"

    def __init__(self, controller: ControllerConfig | None = None) -> None:
        self.controller = DrivingController(controller)
        self.target_speed = 25.0

    def reset(self, env: Any) -> None:
        self.controller.reset()
        speed = float(env.unwrapped.vehicle.speed)
        self.target_speed = min((20.0, 25.0, 30.0), key=lambda v: abs(v - speed))

    def plan(self, env: Any, n_waypoints: int = 6) -> ParsedAnswer:
        import copy

        from highway_env.vehicle.behavior import IDMVehicle

        u = env.unwrapped
        ego = u.vehicle
        road = copy.deepcopy(u.road)
        twin = road.vehicles[u.road.vehicles.index(ego)]
        idm = IDMVehicle(road, twin.position.copy(), twin.heading, twin.speed, target_lane_index=twin.lane_index,
                         target_speed=self.target_speed)  # fmt: skip
        road.vehicles[road.vehicles.index(twin)] = idm
        frames = int(u.config["simulation_frequency"] // u.config["policy_frequency"])
        c, sn = math.cos(ego.heading), math.sin(ego.heading)
        waypoints, speeds = [], []
        for _ in range(n_waypoints):
            for _ in range(frames):
                road.act()
                road.step(1.0 / u.config["simulation_frequency"])
            dx, dy = float(idm.position[0] - ego.position[0]), float(idm.position[1] - ego.position[1])
            waypoints.append((dx * c + dy * sn, -dx * sn + dy * c))
            speeds.append(float(idm.speed))
        return ParsedAnswer(speed=speeds[0], waypoints=waypoints, ok=True)

    def act(self, env: Any, tracker: Any) -> PolicyStep:
        ego = env.unwrapped.vehicle
        c = self.controller
        point = lane_keeping_point(ego, c.lookahead(ego.speed))
        return PolicyStep(command=c.command(self.plan(env), float(ego.speed), point))


class AnswerPolicy(Policy):
    """Prompt -> answer text (from `answer_fn`) -> `parse_answer` -> controller, with the safe fallback.

    Args:
        answer_fn (`Callable[[str], str]`): the answer text for a prompt (may raise `ValueError` or
            `RuntimeError`: that step falls back).
        name (`str`, *optional*, defaults to `"answers"`): the policy's name in the results.
        controller (`ControllerConfig`, *optional*): gains and limits.
    """

    def __init__(
        self,
        answer_fn: Callable[[str], str],
        name: str = "answers",
        controller: ControllerConfig | None = None,
    ) -> None:
        self.answer_fn = answer_fn
        self.name = name
        self.controller = DrivingController(controller)

    def reset(self, env: Any) -> None:
        self.controller.reset()

    def generate_text(self, prompt: str) -> str:
        return self.answer_fn(prompt)

    def act(self, env: Any, tracker: Any) -> PolicyStep:
        ego = env.unwrapped.vehicle
        speed = float(ego.speed)
        lane_point = lane_keeping_point(ego, self.controller.lookahead(speed))
        start = time.perf_counter()
        try:
            text = self.generate_text(tracker.prompt())
        except (ValueError, RuntimeError) as err:  # a broken generation must not end the run
            latency = 1000.0 * (time.perf_counter() - start)
            reason = f"generation failed: {type(err).__name__}: {err}"[:300]
            command = self.controller.fallback(speed, lane_point, reason)
            return PolicyStep(command=command, latency_ms=latency, text=None, parsed=None)
        parsed = parse_answer(text)
        latency = 1000.0 * (time.perf_counter() - start)
        command = self.controller.command(parsed, speed, lane_point)
        if command.fallback and parsed.error:
            command.reason = f"{command.reason} ({parsed.error})"[:300]
        return PolicyStep(command=command, latency_ms=latency, text=text, parsed=parsed)


class ModelPolicy(AnswerPolicy):
    """A trained `DriveCodeForCausalLM` arm driving through the controller.

    Args:
        model (`DriveCodeForCausalLM`): any `number_mode`.
        processor (`DriveCodeProcessor`): the arm's processor (its normalisation statistics).
        name (`str`, *optional*): defaults to the model's `number_mode`.
        controller (`ControllerConfig`, *optional*): gains and limits.
        max_new_tokens (`int`, *optional*, defaults to 200): generation budget per step.
    """

    def __init__(
        self,
        model: Any,
        processor: Any,
        name: str | None = None,
        controller: ControllerConfig | None = None,
        max_new_tokens: int = 200,
    ) -> None:
        super().__init__(self.generate_text, name or str(model.config.number_mode), controller)
        self.model = model.eval()
        self.processor = processor
        self.max_new_tokens = max_new_tokens
        self.decode_steps: list[int] = []

    def generate_text(self, prompt: str) -> str:
        import torch

        processor, model = self.processor, self.model
        eos = processor.tokenizer.eos_token_id
        inputs = processor(
            text=[[{"from": "human", "value": prompt}]],
            add_generation_prompt=True,
            padding=True,
            padding_side="left",
            return_tensors="pt",
        )
        with torch.inference_mode():
            out = model.generate(
                input_ids=inputs["input_ids"],
                attention_mask=inputs["attention_mask"],
                number_values=inputs.get("number_values"),
                max_new_tokens=self.max_new_tokens,
                do_sample=False,
                return_dict_in_generate=True,
            )
        prompt_len = inputs["input_ids"].shape[1]
        ids = out.sequences[0, prompt_len:]
        values = getattr(out, "number_values", None)
        finished = (ids == eos).nonzero()
        length = int(finished[0]) + 1 if len(finished) else int(ids.shape[0])
        self.decode_steps.append(length)
        values = values[0, prompt_len : prompt_len + length] if values is not None else None
        text = processor.decode(ids[:length], number_values=values, skip_special_tokens=True).strip()
        return text


def load_model_policy(
    checkpoint: str | Path,
    name: str | None = None,
    controller: ControllerConfig | None = None,
    max_new_tokens: int = 200,
) -> ModelPolicy:
    """A `ModelPolicy` from a folder holding a saved model and processor (`save_pretrained` of both)."""
    from ..models.drivecode.modeling_drivecode import DriveCodeForCausalLM
    from ..models.drivecode.processing_drivecode import DriveCodeProcessor

    path = Path(checkpoint)
    if not (path / "config.json").is_file():
        raise FileNotFoundError(f"load_model_policy: {path} holds no config.json (not a saved model folder)")
    model = DriveCodeForCausalLM.from_pretrained(path)
    processor = DriveCodeProcessor.from_pretrained(path)
    return ModelPolicy(model, processor, name=name, controller=controller, max_new_tokens=max_new_tokens)
