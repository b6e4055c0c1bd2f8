"""Closed-loop driving: controller laws, metrics, and short episodes end to end (tiny model, scripted answers)."""

from __future__ import annotations

import json
import math
import re

import numpy as np
import pytest

pytest.importorskip("highway_env")

from drivecode_hf.driving.closed_loop import (  # noqa: E402
    INFRACTION_PENALTIES,
    EpisodeResult,
    EpisodeSettings,
    comfort_metrics,
    run_episode,
    seed_grid,
    summarize,
)
from drivecode_hf.driving.controller import (  # noqa: E402
    ControllerConfig,
    DrivingController,
    SpeedPID,
    curvature_to_steer_deg,
    lookahead_point,
    pure_pursuit_steer_deg,
)
from drivecode_hf.driving.policies import (  # noqa: E402
    AnswerPolicy,
    ConstantSpeedPolicy,
    ExpertPlanPolicy,
    ExpertPolicy,
)
from drivecode_hf.evaluation.answers import ParsedAnswer, format_answer  # noqa: E402

# --------------------------------------------------------------------------------------------------------------
# Controller


def test_speed_pid_reaches_target_in_one_step_and_clips():
    pid = SpeedPID(kp=2.0, ki=0.0, kd=0.0, dt=0.5, integral_limit=10.0, limits=(-5.0, 5.0))
    assert pid(21.0, 20.0) == pytest.approx(2.0)  # +1 m/s in 0.5 s
    assert pid(40.0, 20.0) == 5.0 and pid(0.0, 20.0) == -5.0


def test_speed_pid_integral_is_bounded():
    pid = SpeedPID(kp=0.0, ki=1.0, kd=0.0, dt=0.5, integral_limit=2.0, limits=(-50.0, 50.0))
    for _ in range(20):
        out = pid(10.0, 0.0)
    assert out == pytest.approx(2.0)


def test_lookahead_point_interpolates_along_the_path():
    path = [(10.0, 0.0), (20.0, 10.0)]
    assert lookahead_point(path, 5.0) == pytest.approx((5.0, 0.0))
    x, y = lookahead_point(path, 10.0 + math.sqrt(2) * 5)
    assert (x, y) == pytest.approx((15.0, 5.0))
    # Beyond the end the last segment is extended.
    assert lookahead_point([(4.0, 0.0)], 10.0) == pytest.approx((10.0, 0.0))


def test_pure_pursuit_signs_and_bicycle_inverse():
    assert pure_pursuit_steer_deg((10.0, 0.0)) == 0.0
    assert pure_pursuit_steer_deg((10.0, 1.0)) > 0  # target to the right -> steer right (positive)
    assert pure_pursuit_steer_deg((10.0, -1.0)) < 0
    # Inverse of highway-env's model: heading rate v sin(beta) / (L/2) with beta = atan(tan(delta) / 2).
    k = 0.01
    delta = math.radians(curvature_to_steer_deg(k, 5.0))
    beta = math.atan(0.5 * math.tan(delta))
    assert math.sin(beta) / 2.5 == pytest.approx(k)


def test_controller_uses_answer_and_falls_back_on_bad_numbers():
    ctrl = DrivingController(ControllerConfig())
    good = ParsedAnswer(speed=21.0, steer=0.0, waypoints=[(10.0 * k, 0.5 * k) for k in range(1, 7)], ok=True)
    cmd = ctrl.command(good, speed=20.0, lane_point=(10.0, 0.0))
    assert not cmd.fallback and cmd.accel == pytest.approx(2.0 + 0.1 * 0.5) and cmd.steer_deg > 0
    for bad in (None, ParsedAnswer(speed=None), ParsedAnswer(speed=float("nan"), steer=1.0),
                ParsedAnswer(speed=20.0, steer=float("inf"), waypoints=None)):  # fmt: skip
        cmd = ctrl.command(bad, speed=20.0, lane_point=(10.0, -1.0))
        assert cmd.fallback and cmd.reason
        assert (
            cmd.accel == -ctrl.config.fallback_decel and cmd.steer_deg < 0
        )  # brakes, steers back to the lane
    # Steering number only: used when waypoints are missing.
    cmd = ctrl.command(ParsedAnswer(speed=20.0, steer=3.0), speed=20.0)
    assert not cmd.fallback and cmd.steer_deg == 3.0
    # Never commands a reverse: braking is limited to reach standstill within the step.
    assert ctrl.command(ParsedAnswer(speed=0.0, steer=0.0), speed=1.0).accel == pytest.approx(-2.0)


def test_controller_config_rejects_unknown_steer_source():
    with pytest.raises(ValueError, match="steer_source"):
        ControllerConfig(steer_source="magic")


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"dt": math.nan}, "dt must be a finite number > 0, got nan"),
        ({"max_speed": math.nan}, "max_speed must be a finite number > 0, got nan"),
        ({"max_steer_deg": math.nan}, "max_steer_deg must be a finite number > 0, got nan"),
        ({"min_lookahead_m": math.nan}, "min_lookahead_m must be a finite number > 0, got nan"),
        ({"kp": math.nan}, "kp must be a finite number >= 0, got nan"),
        ({"fallback_decel": -1.0}, "fallback_decel must be a finite number >= 0, got -1.0"),
        ({"accel_limits": (5.0, -5.0)}, "accel_limits must be finite (low, high) with low <= 0 <= high"),
        ({"accel_limits": (-5.0, math.inf)}, "accel_limits must be finite (low, high) with low <= 0 <= high"),
    ],
)
def test_controller_config_refuses_values_that_give_silently_wrong_commands(kwargs, message):
    # Before, only `dt <= 0` was checked (NaN passed it): a NaN max_speed made every command full braking, a NaN
    # max_steer_deg a NaN steering command, a NaN gain full throttle.
    with pytest.raises(ValueError, match=re.escape(message)):
        ControllerConfig(**kwargs)
    ControllerConfig(kd=0.0, ki=0.0, lookahead_time_s=0.0, accel_limits=[-6.0, 3.0])  # edge values still pass


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"route_speed": math.nan}, "route_speed must be a finite number > 0, got nan"),
        ({"route_speed": math.inf}, "route_speed must be a finite number > 0, got inf"),
        ({"route_speed": 0.0}, "route_speed must be a finite number > 0, got 0.0"),
        ({"n_steps": math.nan}, "n_steps must be a whole number >= 1, got nan"),
        ({"n_steps": 2.5}, "n_steps must be a whole number >= 1, got 2.5"),
        ({"n_steps": 0}, "n_steps must be a whole number >= 1, got 0"),
    ],
)
def test_episode_settings_refuse_values_that_measure_nothing(kwargs, message):
    # A NaN route speed passed `<= 0` and gave a 1 m route: every episode "completed" it at its first step (DS 1).
    with pytest.raises(ValueError, match=re.escape(message)):
        EpisodeSettings(**kwargs)
    assert (
        EpisodeSettings(n_steps=np.int64(8), route_speed=np.float32(15.0)).n_steps == 8
    )  # numpy numbers pass


# --------------------------------------------------------------------------------------------------------------
# Metrics


def _episode(**kw) -> EpisodeResult:
    base = dict(policy="p", scenario="highway", seed=0, steps=10, end_reason="timeout", route_length=100.0,
                progress=50.0, route_completion=0.5, collisions=0, off_road=0, fallbacks=0, stalled=False,
                infraction_penalty=1.0, driving_score=0.5, success=False, mean_speed=20.0, jerk=0.0, comfort=1.0)  # fmt: skip
    base.update(kw)
    return EpisodeResult(**base)


def test_summarize_means_rates_and_cis():
    eps = [_episode(driving_score=1.0, success=True, route_completion=1.0), _episode(collisions=1, driving_score=0.3),
           _episode(fallbacks=5, latencies_ms=[10.0, 30.0]), _episode(latencies_ms=[20.0])]  # fmt: skip
    s = summarize(eps, n_bootstrap=200)
    assert s["n_episodes"] == 4 and s["driving_score"] == pytest.approx((1.0 + 0.3 + 0.5 + 0.5) / 4)
    assert s["collision"] == 0.25 and s["success"] == 0.25 and s["fallback_rate"] == pytest.approx(0.5 / 4)
    lo, hi = s["driving_score_ci"]
    assert lo <= s["driving_score"] <= hi and lo < hi
    assert s["latency_ms_median"] == 20.0


def test_closed_loop_cis_resample_an_episode_with_all_its_training_seeds():
    # Every training seed drives the same (scenario, seed) episodes: they are one draw of episodes, so two seeds
    # that scored alike must not give a CI ~1/sqrt(2) as wide as one seed's (as 12 independent episodes would).
    from drivecode_hf.demo import DemoSettings, summarize_closed_loop

    scores = [0.1, 0.9, 0.4, 0.7, 0.2, 1.0]

    def drive(policy, train_seeds, shift=0.0):
        out = []
        for k in train_seeds:
            for i, v in enumerate(scores):
                episode = _episode(policy=policy, seed=i, driving_score=v + shift)
                episode.train_seed = k
                out.append(episode)
        return out

    one, two = summarize(drive("p", [0]), n_bootstrap=500), summarize(drive("p", [0, 1]), n_bootstrap=500)
    assert two["driving_score"] == pytest.approx(one["driving_score"])
    assert two["driving_score_ci"] == pytest.approx(one["driving_score_ci"])
    assert two["driving_score_ci"][1] - two["driving_score_ci"][0] > 0.3
    grid = seed_grid(drive("p", [0, 1])[:-1] + drive("p", [0])[:1], [float(i) for i in range(12)])
    assert grid.shape == (2, 7) and math.isnan(grid[1, 5]) and grid[0, 6] == 11.0  # missing; driven twice
    # The main job's paired drivecode-minus-text differences: resampled the same way.
    settings = DemoSettings(n_bootstrap=500)
    rng = [0.3, -0.2, 0.5, 0.0, 0.1, 0.4]
    for seeds in ([0], [0, 1]):
        episodes = drive("text", seeds)
        for e in drive("drivecode", seeds):
            e.driving_score += rng[e.seed]
            episodes.append(e)
        paired = summarize_closed_loop(episodes, {"drivecode": seeds, "text": seeds}, settings)["paired"]
        ci = paired["drivecode_vs_text"]["in_distribution"]["ci"]
        if seeds == [0]:
            expected = ci
    assert ci == pytest.approx(expected) and ci[1] - ci[0] > 0.2
    # In distribution means the scenarios the arms were trained on, whatever they are.
    dense = drive("text", [0])
    for e in dense:
        e.scenario = "dense"
    closed = summarize_closed_loop(dense, {"text": [0]}, DemoSettings(n_bootstrap=50, scenarios=("dense",)))
    assert (
        closed["text"]["in_distribution"]["n_episodes"] == 6 and closed["text"]["out_of_distribution"] is None
    )


def test_results_json_stores_nan_as_null_and_reads_it_back_as_nan():
    from drivecode_hf.driving.closed_loop import episodes_from_results
    from drivecode_hf.evaluation.report import json_safe

    short = _episode(steps=1, jerk=math.nan, comfort=math.nan)  # too short for a jerk
    text = json.dumps(json_safe({"episodes": [short.to_dict(), _episode().to_dict()]}), allow_nan=False)
    (again, other) = episodes_from_results(json.loads(text))
    assert math.isnan(again.jerk) and math.isnan(again.comfort) and again.steps == 1 and other.jerk == 0.0
    assert summarize([again, other], n_bootstrap=20)["jerk"] == 0.0


def test_drive_results_are_replaced_whole_or_not_at_all(tmp_path, file_size_limit):
    # Before, results.json was rewritten in place: a write that failed part way left half of it, naming no file.
    from drivecode_hf.driving.closed_loop import write_results

    settings = {"in_distribution": ["highway"], "out_of_distribution": [], "seeds": [0], "n_steps": 10,
                "route_speed": 20.0}  # fmt: skip
    episodes = [_episode(seed=s) for s in range(20)]
    results = {"policies": {"p": summarize(episodes, n_bootstrap=5)}, "settings": settings}
    write_results(tmp_path, results, episodes, plots=False)
    earlier = (tmp_path / "results.json").read_bytes()
    with file_size_limit(len(earlier) // 2), pytest.raises(OSError) as failed:
        write_results(tmp_path, results, episodes * 2, plots=False)
    assert (tmp_path / "results.json").read_bytes() == earlier
    assert f"cannot write {tmp_path / 'results.json'}" in str(failed.value)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["results.json", "results.md"]


def test_drive_plots_take_the_place_of_the_earlier_ones_only_with_the_new_results(tmp_path, monkeypatch):
    # Before, the plots were drawn in place before results.json: an interruption while drawing left this run's
    # episode.png beside the earlier run's results.json, and a plot that failed cost the results.
    import drivecode_hf.driving.closed_loop as closed_loop

    settings = {"in_distribution": ["highway"], "out_of_distribution": [], "seeds": [0], "n_steps": 10,
                "route_speed": 20.0}  # fmt: skip

    def run(score):
        eps = [_episode(seed=s, driving_score=score, trajectory=[[200.0, 0.0], [210.0, 0.5]], latencies_ms=[5.0],
                        batch_sizes=[1]) for s in range(2)]  # fmt: skip
        return {"policies": {"p": summarize(eps, n_bootstrap=5)}, "settings": settings}, eps

    closed_loop.write_results(tmp_path, *run(0.5))
    before = {p.name: p.read_bytes() for p in tmp_path.iterdir()}
    assert sorted(before) == ["episode.png", "latency.png", "results.json", "results.md"]
    real = closed_loop.plot_latency

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt  # Ctrl-C while the second plot is drawn

    monkeypatch.setattr(closed_loop, "plot_latency", interrupted)
    with pytest.raises(KeyboardInterrupt):
        closed_loop.write_results(tmp_path, *run(0.9))
    assert {p.name: p.read_bytes() for p in tmp_path.iterdir()} == before  # no new plot, no temporary file

    def broken(*args, **kwargs):
        raise RuntimeError("no font")

    monkeypatch.setattr(closed_loop, "plot_latency", broken)
    with pytest.warns(RuntimeWarning, match=r"latency.png not drawn \(RuntimeError: no font\)"):
        files = closed_loop.write_results(tmp_path, *run(0.9))
    saved = json.loads((tmp_path / "results.json").read_text())
    assert saved["policies"]["p"]["driving_score"] == 0.9 and files["latency_plot"] is None
    assert sorted(p.name for p in tmp_path.iterdir()) == ["episode.png", "results.json", "results.md"]
    assert (tmp_path / "episode.png").read_bytes() != before["episode.png"]  # this run's
    monkeypatch.setattr(closed_loop, "plot_latency", real)


def test_comfort_metrics():
    dt = 0.5
    jerk, comfort = comfort_metrics([20.0] * 6, [0.0] * 6, dt)
    assert jerk == 0.0 and comfort == 1.0
    # Accel 1, 1, -6, -6 m/s^2: jerk 0, -14, 0 m/s^3; step 1 jerks too hard, step 2 brakes below -4.05.
    jerk, comfort = comfort_metrics([20.0, 20.5, 21.0, 18.0, 15.0], [0.0] * 5, dt)
    assert jerk == pytest.approx((0 + 14 + 0) / 3) and comfort == pytest.approx(1 / 3)
    # A 0.6 rad/s yaw rate at 20 m/s is 12 m/s^2 of lateral acceleration: uncomfortable.
    assert comfort_metrics([20.0] * 4, [0.0, 0.0, 0.3, 0.3], dt)[1] == pytest.approx(0.5)
    assert math.isnan(comfort_metrics([1.0, 2.0], [0.0, 0.0], dt)[0])


# --------------------------------------------------------------------------------------------------------------
# Episodes


def _straight_answer(prompt: str) -> str:
    # A plausible answer: keep 25 m/s, drive straight ahead along the lane.
    wps = [(12.5 * k, 0.0) for k in range(1, 7)]
    return format_answer({"speed": 25.0, "steer": 0.0, "accel": 0.0, "waypoints": wps,
                          "action": "The car keeps its lane.", "justification": "The road ahead is clear."})  # fmt: skip


def test_scripted_answers_drive_and_bad_answers_are_counted_as_fallbacks():
    settings = EpisodeSettings(n_steps=4, route_speed=40.0)  # an 80 m route: not finished in 4 steps
    good = run_episode(AnswerPolicy(_straight_answer, name="good"), "highway", 3, settings)
    assert good.steps == 4 and good.fallbacks == 0 and good.progress > 40.0 and len(good.latencies_ms) == 4
    calls = []

    def flaky(prompt: str) -> str:
        calls.append(prompt)
        k = len(calls)
        if k == 2:
            return "Speed: nan m/s. Steering: 0.00 degrees."  # non-finite number
        if k == 3:
            raise RuntimeError("generation broke")  # a generation error never ends the run
        return _straight_answer(prompt) if k != 4 else "garbage"

    with pytest.warns(
        RuntimeWarning, match=r"flaky: generation failed \(RuntimeError: generation broke\)"
    ) as seen:
        bad = run_episode(AnswerPolicy(flaky, name="flaky"), "highway", 3, settings)
    assert len([w for w in seen if issubclass(w.category, RuntimeWarning)]) == 1  # the first failure only
    assert bad.steps == 4 and bad.fallbacks == 3 and len(bad.fallback_reasons) == 3
    assert "generation failed" in bad.fallback_reasons[1]
    assert bad.infraction_penalty == pytest.approx(INFRACTION_PENALTIES["fallback"] ** 3)
    assert bad.driving_score == pytest.approx(bad.route_completion * bad.infraction_penalty)
    assert not bad.success
    # The prompt is the training prompt of the state: the data generator's tracker on the same start.
    from drivecode_hf.data.highway import QUESTION, DrivingStateTracker, make_env

    env = make_env("highway", 3)
    tracker = DrivingStateTracker()
    tracker.reset(env)
    assert calls[0] == tracker.prompt() and calls[0].endswith(QUESTION)
    assert calls[1] != calls[0]  # the state moved on
    env.close()


def test_expert_and_constant_share_the_start():
    settings = EpisodeSettings(n_steps=3)
    a = run_episode(ExpertPolicy(), "highway", 5, settings)
    b = run_episode(ConstantSpeedPolicy(), "highway", 5, settings)
    assert a.trajectory[0] == b.trajectory[0] and a.route_length == b.route_length
    assert a.fallbacks == b.fallbacks == 0 and not a.latencies_ms
    # The expert's own plan through the controller drives (no fallback, no infraction, real progress).
    long_route = EpisodeSettings(n_steps=3, route_speed=40.0)
    a = run_episode(ExpertPolicy(), "highway", 5, long_route)
    c = run_episode(ExpertPlanPolicy(), "highway", 5, long_route)
    assert c.trajectory[0] == a.trajectory[0] and c.fallbacks == c.collisions == c.off_road == 0
    assert c.end_reason == a.end_reason == "timeout" and math.dist(c.trajectory[-1], a.trajectory[-1]) < 3.0


def test_expert_plan_answers_the_steering_label_and_follows_the_steer_source():
    # Before, the plan had no steering number: with `--steer-source steer` or `blend` the expert-plan anchor drove
    # by its waypoints alone (trajectory identical to `waypoints`) while the arms drove by their steering number.
    import math

    from drivecode_hf.data.highway import expert_labels_here
    from drivecode_hf.driving.closed_loop import _Episode

    policy = ExpertPlanPolicy()
    episode = _Episode(policy, "merge", 10_000, EpisodeSettings(n_steps=4), 0)
    try:
        policy.reset(episode.env)
        episode.apply(policy.act(episode.env, episode.tracker))  # merge 10000 changes lanes from here on
        plan = policy.plan(episode.env)
        label = expert_labels_here(episode.env, episode.tracker, policy.target_speed)
    finally:
        episode.env.close()
    assert abs(plan.steer) > 1.0 and plan.steer == pytest.approx(math.degrees(label["steer"]))  # the data's
    settings = EpisodeSettings(n_steps=3)
    drives = {
        source: run_episode(
            ExpertPlanPolicy(ControllerConfig(steer_source=source)), "merge", 10_000, settings
        )
        for source in ("waypoints", "steer")
    }
    assert drives["steer"].trajectory != drives["waypoints"].trajectory
    assert drives["steer"].fallbacks == drives["steer"].collisions == drives["steer"].off_road == 0


@pytest.fixture(scope="module")
def tiny_checkpoint(tmp_path_factory):
    """An untrained 1-layer drivecode arm with a tokenizer fitted on a few simulator prompts."""
    from drivecode_hf.data.highway import generate_dataset
    from drivecode_hf.training.experiment import ModelSize, build_model, build_processor, build_tokenizer

    samples = generate_dataset(
        None, n_episodes=1, steps_per_episode=3, scenarios=("highway",), progress=False
    )
    tokenizer = build_tokenizer(samples, vocab_size=300)
    processor = build_processor(tokenizer, "drivecode", samples)
    size = ModelSize(hidden_size=16, num_hidden_layers=1, num_attention_heads=2, intermediate_size=32)
    model = build_model(processor, "drivecode", size, seed=0)
    folder = tmp_path_factory.mktemp("tiny_arm")
    model.save_pretrained(folder)
    processor.save_pretrained(folder)
    return folder


def test_drive_command_end_to_end_with_a_tiny_model(tiny_checkpoint, tmp_path):
    from drivecode_hf.cli import main

    out = tmp_path / "drive"
    argv = ["drive", "--checkpoint", str(tiny_checkpoint), "--policies", "drivecode", "constant",
            "--episodes", "1", "--steps", "2", "--scenario", "highway", "dense", "--max-new-tokens", "6",
            "--bootstrap", "20", "--output", str(out)]  # fmt: skip
    assert main(argv) == 0
    results = json.loads((out / "results.json").read_text(), parse_constant=pytest.fail)  # standard JSON
    dc = results["policies"]["drivecode"]
    assert set(results["policies"]) == {"drivecode", "constant"}
    for key in ("driving_score", "route_completion", "success", "collision", "mean_speed", "jerk", "comfort"):
        assert key in dc and f"{key}_ci" in dc
    assert dc["in_distribution"]["n_episodes"] == 1 and dc["out_of_distribution"]["n_episodes"] == 1
    # An untrained model writes no parsable answer in 6 tokens: every step is a counted fallback.
    assert dc["fallbacks_total"] == dc["n_steps"] > 0 and dc["fallback_rate"] == 1.0
    assert dc["latency_ms_median"] > 0 and results["policies"]["constant"]["latency_ms_median"] is None
    assert 1 <= dc["mean_decode_steps"] <= 6
    assert (out / "results.md").read_text().startswith("| policy |")
    assert (out / "episode.png").stat().st_size > 0 and (out / "latency.png").stat().st_size > 0
    from drivecode_hf.driving.closed_loop import episodes_from_results

    eps = episodes_from_results(results)
    assert [(e.policy, e.scenario) for e in eps] == [
        ("drivecode", "highway"), ("constant", "highway"), ("drivecode", "dense"), ("constant", "dense")
    ]  # fmt: skip
    assert sum(e.fallbacks for e in eps if e.policy == "drivecode") == dc["fallbacks_total"]


def test_drive_names_unknown_policies_in_one_error_line(tiny_checkpoint, tmp_path, capsys):
    from drivecode_hf.cli import main

    argv = ["drive", "--checkpoint", str(tiny_checkpoint), "--policies", "drivecode", "bogus", "--output",
            str(tmp_path / "drive")]  # fmt: skip
    assert main(argv) == 2
    line = capsys.readouterr().err.strip().splitlines()[-1]  # before: without the `error:` every mistake has
    assert line.startswith(
        "drivecode drive: error: --policies: unknown policies ['bogus']; arms found: ['drivecode']"
    )
    assert not (tmp_path / "drive").exists()


def test_drive_refuses_frames_render_for_a_text_arm_before_driving(tiny_checkpoint, tmp_path, capsys):
    # Before, load_model_policy's "frames=True, but ... is a text model" (not naming --frames), after earlier arms loaded.
    from drivecode_hf.cli import main

    argv = [
        "drive",
        "--checkpoint",
        str(tiny_checkpoint),
        "--frames",
        "render",
        "--output",
        str(tmp_path / "drive"),
    ]
    assert main(argv) == 2
    line = capsys.readouterr().err.strip().splitlines()[-1]
    assert line.startswith("drivecode drive: error: --frames render: the arms ['drivecode'] are text models")
    assert not (tmp_path / "drive").exists()


def test_trace_episode_script_records_every_step_the_episode_ran(
    tiny_checkpoint, tmp_path, monkeypatch, capsys
):
    from pathlib import Path

    monkeypatch.syspath_prepend(str(Path(__file__).resolve().parents[1] / "benchmarks"))
    from trace_episode import main as trace_main

    trace = tmp_path / "trace.jsonl"
    argv = ["--checkpoint", str(tiny_checkpoint), "--scenario", "highway", "--seed", "30000", "--steps", "3",
            "--max-new-tokens", "6", "--prompts", "--jsonl", str(trace)]  # fmt: skip
    assert trace_main(argv) == 0
    rows = [json.loads(line) for line in trace.read_text().splitlines()]
    out = capsys.readouterr().out
    # The same episode through the public loop: the trace holds one row per step it ran, from its start pose.
    from drivecode_hf.driving import EpisodeSettings, load_model_policy, run_episode

    episode = run_episode(
        load_model_policy(tiny_checkpoint, max_new_tokens=6), "highway", 30000, EpisodeSettings(n_steps=3)
    )
    assert [r["step"] for r in rows] == list(range(episode.steps))
    assert [[r["x"], r["y"]] for r in rows] == episode.trajectory[:-1]
    for r in rows:
        assert "Predict speed" in r["prompt"] and f"Lane {r['lane']}," in r["prompt"]
        assert isinstance(r["answer"], str) and r["fallback"]  # untrained: 6 tokens parse to nothing usable
        assert r["prompt"] in out and r["answer"] in out
    assert f"highway seed 30000: {episode.end_reason} after {episode.steps} steps" in out


def test_dagger_labels_equal_the_generators_where_the_expert_itself_stands():
    # At step 0 the ego is where the data generator's expert starts (same env seed): the DAgger row's prompt and
    # labels must be the generator's. Afterwards the policy (here the lane keeper) drives its own states.
    from drivecode_hf.data.highway import generate_dataset
    from drivecode_hf.driving.dagger import collect_dagger_samples

    expert = generate_dataset(
        None,
        n_episodes=1,
        steps_per_episode=3,
        scenarios=("highway",),
        seed=0,
        test_fraction=0,
        progress=False,
    )
    rows = collect_dagger_samples(
        ConstantSpeedPolicy(), ("highway",), n_episodes=1, seed=0, n_steps=4, progress=False
    )
    assert len(rows) >= 2 and all(r["origin"] == "dagger" and r["split"] == "train" for r in rows)
    assert rows[0]["id"] == expert[0]["id"] + "-dagger"
    assert rows[0]["conversations"] == expert[0]["conversations"]
    assert rows[0]["targets"] == expert[0]["targets"]
    assert len({r["id"] for r in rows}) == len(rows)


def test_dagger_refuses_a_policy_that_reads_frames():
    # Its episode rendered and its prompts started with `<image>`, but the rows held no frame: a data set of image
    # placeholders without images, from the Python API (`drivecode dagger` refuses such a checkpoint already).
    from drivecode_hf.driving.dagger import collect_dagger_samples

    vlm = AnswerPolicy(_straight_answer, name="vlm", frames=True)
    with pytest.raises(ValueError, match=r"policy 'vlm' reads rendered frames .*DAgger rows have none"):
        collect_dagger_samples(vlm, ("highway",), n_episodes=1, n_steps=1, progress=False)
    rows = collect_dagger_samples(
        AnswerPolicy(_straight_answer, name="text"), ("highway",), n_episodes=1, n_steps=1, progress=False
    )
    assert rows and not rows[0]["conversations"][0]["value"].startswith("<image>")


def test_dagger_command_writes_a_data_folder_with_the_source_rows(tiny_checkpoint, tmp_path, capsys):
    from drivecode_hf.cli import main
    from drivecode_hf.data.dataset_io import load_driving_dataset
    from drivecode_hf.data.highway import generate_dataset

    source = tmp_path / "data"
    generate_dataset(source, n_episodes=2, steps_per_episode=3, scenarios=("highway",), progress=False)
    out = tmp_path / "data_dagger"
    argv = ["dagger", "--checkpoint", str(tiny_checkpoint), "--data", str(source), "--output", str(out),
            "--episodes", "1", "--steps", "2"]  # fmt: skip
    assert main(argv) == 0
    assert "warning" not in capsys.readouterr().err  # the default seeds (40000..) are not drive's
    before, after = load_driving_dataset(source), load_driving_dataset(out)  # both check their meta.json
    added = [r for r in after["train"] if r["origin"] == "dagger"]
    assert added and len(after["train"]) == len(before["train"]) + len(added)
    assert after["test"]["id"] == before["test"]["id"]
    meta = json.loads((out / "meta.json").read_text())
    assert meta["dagger"]["rows"] == len(added) and meta["counts"]["train"] == len(after["train"])
    # Every count of meta.json is of the rows in the folder's own files, not the source's.
    written = [r for split in ("train", "test") for r in json.loads((out / f"{split}.json").read_text())]
    scenarios = [r["scenario"] for r in written]
    assert meta["counts"]["per_scenario"] == {s: scenarios.count(s) for s in dict.fromkeys(scenarios)}
    assert sum(meta["counts"]["per_scenario"].values()) == meta["counts"]["train"] + meta["counts"]["test"]
    assert "## DAgger round" in (out / "README.md").read_text()
    assert meta["dagger_rounds"] == [meta["dagger"]]
    # A second round over the first one's folder keeps the first round's record (it replaced it) next to its own.
    again = tmp_path / "data_dagger2"
    argv2 = [*argv[:5], "--output", str(again), "--episodes", "1", "--steps", "2", "--seed", "40100"]
    argv2[4] = str(out)
    assert main(argv2) == 0
    meta2 = json.loads((again / "meta.json").read_text())
    assert meta2["dagger"]["seed"] == 40100 and meta2["dagger"]["source"] == str(out)
    assert meta2["dagger_rounds"] == [meta["dagger"], meta2["dagger"]]
    card = (again / "README.md").read_text()
    assert "## DAgger rounds" in card and "in 2 rounds" in card and f"those of `{source}`" in card
    rows2 = load_driving_dataset(again)["train"]
    assert sum(r["origin"] == "dagger" for r in rows2) == len(added) + meta2["dagger"]["rows"]
    # A misspelt scenario is named before the model loads (it was named after, by the episode loop).
    capsys.readouterr()
    assert main([*argv, "--scenario", "hiway"]) == 2
    assert (
        capsys.readouterr()
        .err.strip()
        .endswith("--scenario: unknown scenarios ['hiway']; known: ['dense', 'highway', 'merge', 'merge3']")
    )
    # The source folder is never the output.
    assert main([*argv[:5], "--output", str(source), *argv[7:]]) == 2
    assert "is the --data folder" in capsys.readouterr().err
    # A plain data folder (a copy of the source, say) is not the command's to replace; an earlier round is.
    # Before, any `drivecode data` folder was replaced without --overwrite.
    import shutil

    shutil.copytree(source, tmp_path / "copy")
    assert main([*argv[:5], "--output", str(tmp_path / "copy"), *argv[7:]]) == 2
    assert "already holds files this command did not write" in capsys.readouterr().err
    assert main([*argv[:5], "--output", str(out), *argv[7:], "--seed", "40100"]) == 0  # its own earlier round
    capsys.readouterr()
    # Seeds drive evaluates on by default get a warning (a model trained on them is driven on its training states).
    assert main([*argv[:5], "--output", str(tmp_path / "on_drive_seeds"), *argv[7:], "--seed", "10003"]) == 0
    assert "env seeds 10003..10003 include `drivecode drive`'s default evaluation seeds (10000..10004)" in (
        capsys.readouterr().err
    )
    # A round on a folder that already holds DAgger rows of its episodes is refused before the model drives
    # (it was refused only after every episode had been driven and labelled).
    again = [*argv[:3], "--data", str(out), "--output", str(tmp_path / "again"), *argv[7:], "--seed", "40100"]
    assert main(again) == 2  # (`out` holds the --seed 40100 round above)
    captured = capsys.readouterr()
    assert (
        "already holds DAgger rows of these episodes (highway-s40100-e00000-t0000-dagger, ...)"
        in captured.err
    )
    assert "DAgger round:" not in captured.out and not (tmp_path / "again").exists()
    # A folder `drivecode data` did not write is named as such: without a meta.json it failed as "No such file
    # or directory: .../meta.json"; with one of its own it drove every episode, then a row without an id failed
    # with a KeyError.
    plain = tmp_path / "plain"
    plain.mkdir()
    for split in ("train", "test"):
        rows = json.loads((source / f"{split}.json").read_text())
        (plain / f"{split}.json").write_text(
            json.dumps([{k: v for k, v in r.items() if k != "id"} for r in rows])
        )
    for meta, why in ((None, "no meta.json"), ({"generator": "mine"}, "its meta.json was not written by")):
        if meta is not None:
            (plain / "meta.json").write_text(json.dumps(meta))
        assert main([*argv[:3], "--data", str(plain), "--output", str(tmp_path / "p"), *argv[7:]]) == 2
        captured = capsys.readouterr()
        assert f"--data {plain} is not a `drivecode data` folder ({why}" in captured.err
        assert "DAgger round:" not in captured.out


def test_resolve_checkpoints_model_folder_and_demo_layout(tmp_path):
    from drivecode_hf.driving.cli import resolve_checkpoints

    def arm(folder, mode):
        folder.mkdir(parents=True)
        (folder / "config.json").write_text(json.dumps({"number_mode": mode}))
        return folder

    single = arm(tmp_path / "single", "xval")
    assert resolve_checkpoints(single) == {"xval": single}
    demo = tmp_path / "demo"
    arm(demo / "work" / "arms" / "text", "text")
    dc = arm(demo / "work" / "arms" / "drivecode", "drivecode")
    arm(demo / "checkpoint", "drivecode")
    assert resolve_checkpoints(demo) == {"drivecode": dc, "text": demo / "work" / "arms" / "text"}
    # A further training seed's arm is driven too, by its folder's name (it was dropped for its number mode's).
    seed1 = arm(demo / "work" / "arms" / "drivecode-seed1", "drivecode")
    assert resolve_checkpoints(demo) == {
        "drivecode": dc,
        "drivecode-seed1": seed1,
        "text": demo / "work" / "arms" / "text",
    }
    with pytest.raises(FileNotFoundError, match="neither a model folder"):
        resolve_checkpoints(tmp_path / "nothing")


def test_resolve_checkpoints_leaves_out_the_arm_runs_of_an_earlier_call(tmp_path, capsys):
    # Before, a demo rerun with fewer training seeds (or arms) into the same folder left the earlier call's
    # `drivecode-seed2/` in work/arms/, and `drivecode drive --checkpoint` drove it as one of this run's arms.
    from drivecode_hf.driving.cli import resolve_checkpoints

    demo = tmp_path / "demo"
    for name, mode in (("drivecode", "drivecode"), ("drivecode-seed1", "drivecode"), ("drivecode-seed2", "drivecode"),
                       ("text", "text"), ("xval", "xval")):  # fmt: skip
        (demo / "work" / "arms" / name).mkdir(parents=True)
        (demo / "work" / "arms" / name / "config.json").write_text(json.dumps({"number_mode": mode}))
    (demo / "work" / "arms" / "drivecode-seed2.json").write_text("{}")
    assert set(resolve_checkpoints(demo)) == {
        "drivecode",
        "drivecode-seed1",
        "drivecode-seed2",
        "text",
        "xval",
    }
    settings = {"arms": ["drivecode", "text"], "train_seeds": 2}
    (demo / "results.json").write_text(json.dumps({"arms": {}, "settings": settings}))
    capsys.readouterr()
    assert set(resolve_checkpoints(demo)) == {"drivecode", "drivecode-seed1", "text"}
    err = capsys.readouterr().err
    assert "left out drivecode-seed2" in err and "left out xval" in err and "seed2.json" not in err


# --------------------------------------------------------------------------------------------------------------
# Lock-step batched episodes and the early stop


def _state_answer(prompt: str) -> str:
    # An answer that depends on the exact prompt (so a mixed-up episode would drive differently).
    import zlib

    h = zlib.crc32(prompt.encode())
    speed, lateral = 22.0 + (h % 600) / 100.0, ((h >> 10) % 41 - 20) / 40.0
    wps = [(11.0 * k, lateral * k) for k in range(1, 7)]
    return format_answer({"speed": speed, "steer": 0.1, "accel": 0.0, "waypoints": wps,
                          "action": "The car keeps its lane.", "justification": "The road ahead is clear."})  # fmt: skip


def _comparable(episodes):
    # Everything but the wall-clock latency and the batch sizes it was measured over.
    return [
        {k: v for k, v in e.to_dict().items() if k not in ("latencies_ms", "batch_sizes")} for e in episodes
    ]


def test_lock_step_episodes_equal_sequential_ones_for_answer_policy():
    from drivecode_hf.driving.closed_loop import run_comparison

    settings = EpisodeSettings(n_steps=8, route_speed=20.0)
    kw = dict(
        scenarios=("highway", "merge"),
        n_episodes=2,
        seed=7,
        settings=settings,
        n_bootstrap=20,
        progress=False,
    )
    policies = lambda: [AnswerPolicy(_state_answer, name="a"), ConstantSpeedPolicy()]  # noqa: E731
    seq_results, seq = run_comparison(policies(), batch_episodes=False, **kw)
    bat_results, bat = run_comparison(policies(), batch_episodes=True, **kw)
    assert _comparable(bat) == _comparable(seq)
    assert [(e.policy, e.scenario, e.seed) for e in bat][:4] == [
        ("a", "highway", 7), ("a", "highway", 8), ("constant", "highway", 7), ("constant", "highway", 8)
    ]  # fmt: skip
    answered = [e for e in bat if e.policy == "a"]
    # All 4 episodes (2 scenarios x 2 seeds) start in one batch; those that end (off-road here) drop out.
    assert [e.batch_sizes[0] for e in answered] == [4, 4, 4, 4]
    assert len({e.steps for e in answered}) > 1 and min(min(e.batch_sizes) for e in answered) < 4
    assert all(set(e.batch_sizes) == {1} for e in seq if e.policy == "a")
    for key in ("driving_score", "route_completion", "collision", "mean_speed", "jerk"):
        assert bat_results["policies"]["a"][key] == seq_results["policies"]["a"][key]
    assert bat_results["settings"]["batch_episodes"] and not seq_results["settings"]["batch_episodes"]
    s = bat_results["policies"]["a"]
    assert s["latency_ms_per_answer_median"] <= s["latency_ms_median"]


def test_lock_step_keeps_one_controller_state_per_episode():
    # The PID integral of one episode must not leak into another run in the same batch.
    from drivecode_hf.driving.closed_loop import run_episodes_lock_step

    settings = EpisodeSettings(n_steps=3, route_speed=40.0)
    policy = AnswerPolicy(_state_answer, name="a")
    together = run_episodes_lock_step(policy, [("highway", 1), ("merge", 2), ("highway", 3)], settings)
    alone = [run_episode(AnswerPolicy(_state_answer, name="a"), s, k, settings) for s, k in
             [("highway", 1), ("merge", 2), ("highway", 3)]]  # fmt: skip
    assert _comparable(together) == _comparable(alone)
    with pytest.raises(TypeError, match="act_batch"):
        run_episodes_lock_step(ExpertPolicy(), [("highway", 1)], settings)


def test_lock_step_episodes_equal_sequential_ones_for_a_tiny_model(tiny_checkpoint):
    from drivecode_hf.driving.closed_loop import run_comparison
    from drivecode_hf.driving.policies import load_model_policy

    settings = EpisodeSettings(n_steps=3)
    kw = dict(
        scenarios=("highway", "dense"),
        n_episodes=2,
        seed=3,
        settings=settings,
        n_bootstrap=20,
        progress=False,
    )
    runs = {}
    for batched in (False, True):
        policy = load_model_policy(tiny_checkpoint, "tiny", max_new_tokens=12)
        _, episodes = run_comparison([policy], batch_episodes=batched, **kw)
        runs[batched] = (episodes, sorted(policy.decode_steps))
    (seq, seq_steps), (bat, bat_steps) = runs[False], runs[True]
    assert _comparable(bat) == _comparable(seq) and bat_steps == seq_steps
    assert all(e.example_answers for e in bat)  # the generated texts themselves are compared above
    assert bat[0].batch_sizes[0] == 4 and seq[0].batch_sizes[0] == 1


def test_control_fields_complete_never_changes_what_the_controller_reads():
    from drivecode_hf.driving.policies import control_fields_complete
    from drivecode_hf.evaluation.answers import parse_answer

    full = _state_answer("any prompt")
    reference = parse_answer(full)
    cuts = [k for k in range(len(full) + 1) if control_fields_complete(full[:k])]
    assert cuts and cuts[0] < full.index("Justification")  # stops before the sentences ...
    first = full[: cuts[0]]
    assert first.rstrip().endswith("Action:")  # ... right where the waypoints field closes
    for k in cuts:
        got = parse_answer(full[:k])
        assert (got.speed, got.steer, got.waypoints) == (
            reference.speed,
            reference.steer,
            reference.waypoints,
        )
    # A field still being written, or missing, never stops the answer.
    assert not control_fields_complete(full[: full.index("Action")])
    no_steer = full.replace("Steering: 0.10 degrees. ", "")
    assert not any(control_fields_complete(no_steer[:k]) for k in range(len(no_steer) + 1))
    assert not control_fields_complete("Speed: 2")
    assert control_fields_complete("Speed: 20.5 m/s. Steering: 0 deg. Waypoints: (1, 2). Justification:")


def test_control_fields_complete_reads_field_names_as_words():
    # "Airspeed:" / "Oversteering:" are no speed / steering for `parse_answer` (its labels are words), so an
    # answer holding only those must not stop early: its real "Speed:" may still come and drive the controller.
    from drivecode_hf.driving.policies import control_fields_complete
    from drivecode_hf.evaluation.answers import parse_answer

    wp = "Waypoints: (1, 2), (3, 4), (5, 6), (7, 8), (9, 10), (11, 12). Action:"
    for head in (
        f"Airspeed: 5 m/s. Steering: 0.1 degrees. {wp}",
        f"Speed: 5 m/s. Oversteering: 0.1 degrees. {wp}",
        "Speed: 5 m/s. Steering: 0.1 degrees. Midwaypoints: (1, 2). Action:",
    ):
        assert not control_fields_complete(head), head
    head = f"Airspeed: 5 m/s. Steering: 0.1 degrees. {wp}"
    assert parse_answer(head).speed is None and parse_answer(head + " Go. Speed: 20.5 m/s.").speed == 20.5
    assert control_fields_complete(head.replace("Airspeed", "Speed"))


def test_early_stop_criterion_on_tokens_keeps_speed_steer_and_waypoints(tiny_checkpoint):
    import torch

    from drivecode_hf.driving.policies import ControlFieldsComplete
    from drivecode_hf.evaluation.answers import parse_answer
    from drivecode_hf.models.drivecode.processing_drivecode import DriveCodeProcessor

    processor = DriveCodeProcessor.from_pretrained(tiny_checkpoint)
    human = {"from": "human", "value": "Speed: 24.00 m/s. What should the ego do?"}
    answer = _state_answer("x")
    prompt = processor(text=[[human]], add_generation_prompt=True, return_tensors="pt")
    full = processor(text=[[human, {"from": "gpt", "value": answer}]], return_tensors="pt")
    n = prompt["input_ids"].shape[1]
    assert torch.equal(full["input_ids"][0, :n], prompt["input_ids"][0])
    ids, values = full["input_ids"], full["number_values"]
    criterion = ControlFieldsComplete(processor, n, batch_size=1)
    stop = next(k for k in range(1, ids.shape[1] - n + 1) if bool(criterion(ids[:, : n + k], None)[0]))
    assert criterion.stopped_at == [stop] and stop < ids.shape[1] - n
    whole = parse_answer(processor.decode(ids[0, n:], number_values=values[0, n:], skip_special_tokens=True))
    cut = processor.decode(
        ids[0, n : n + stop], number_values=values[0, n : n + stop], skip_special_tokens=True
    )
    got = parse_answer(cut)
    assert whole.ok and whole.waypoints and "Justification" not in cut
    assert (got.speed, got.steer, got.waypoints) == (whole.speed, whole.steer, whole.waypoints)
    assert DrivingController().usable(got) == (True, None)


def test_episode_plot_draws_the_lanes_wherever_the_episode_drove(tmp_path, monkeypatch):
    # highway-env's highway lanes are 10 km long; they had been drawn up to x = 2000 m only, so a long episode
    # (e.g. --steps 160 --route-speed 30) was drawn over an empty road past that point.
    pytest.importorskip("matplotlib")
    import matplotlib.pyplot as plt

    figures, close = [], plt.close
    monkeypatch.setattr(plt, "close", figures.append)  # keep the figure to look at it
    from drivecode_hf.driving.closed_loop import plot_episodes

    far = _episode(seed=10_000, trajectory=[[1900.0, 0.0], [2100.0, 0.5], [2400.0, 4.0]])
    assert plot_episodes(tmp_path / "episode.png", [far]) is not None
    (ax,) = figures[0].axes
    lanes = [line.get_xdata() for line in ax.lines if line.get_color() == "0.75"]
    assert lanes and max(float(np.max(x)) for x in lanes) >= 2400.0
    assert min(float(np.min(x)) for x in lanes) <= 1900.0
    close(figures[0])


def test_drive_arms_helper_and_episode_plot(tiny_checkpoint, tmp_path):
    from drivecode_hf.driving.closed_loop import drive_arms, plot_episodes

    settings = EpisodeSettings(n_steps=2)
    results, episodes = drive_arms({"tiny": tiny_checkpoint}, ("highway", "dense"), 1, seed=4, settings=settings,
                                   progress=False, max_new_tokens=6, n_bootstrap=20)  # fmt: skip
    assert list(results["policies"]) == ["tiny", "expert", "constant"]
    assert 1 <= results["policies"]["tiny"]["mean_decode_steps"] <= 6
    assert results["checkpoints"] == {"tiny": str(tiny_checkpoint)} and results["settings"]["stop_early"]
    assert {(e.policy, e.scenario) for e in episodes} == {
        (p, s) for p in results["policies"] for s in ("highway", "dense")
    }
    png = plot_episodes(tmp_path / "ep.png", episodes, policies=["constant", "tiny"])
    assert png is not None and png.stat().st_size > 0
    assert plot_episodes(tmp_path / "none.png", episodes, policies=["nobody"]) is None
    with pytest.raises(ValueError, match="clash"):
        drive_arms({"expert": tiny_checkpoint}, ("highway",), 1, settings=settings, progress=False)
    with pytest.raises(ValueError, match="unknown anchor"):
        drive_arms({}, ("highway",), 1, settings=settings, anchors=["oracle"], progress=False)


def test_model_policy_generation_errors_fall_back_per_prompt(tiny_checkpoint):
    from drivecode_hf.driving.policies import load_model_policy

    policy = load_model_policy(tiny_checkpoint, "tiny", max_new_tokens=4)

    def fake_generate(prompts):
        if "bad" in prompts:
            raise RuntimeError("boom")
        return ["ok"] * len(prompts)

    policy._generate = fake_generate
    out = policy.generate_texts(["a", "bad", "c"])  # the batch fails: each prompt is retried alone
    assert out[0] == out[2] == "ok" and isinstance(out[1], RuntimeError)
    policy._generate = lambda prompts: (_ for _ in ()).throw(ValueError("broken numbers"))
    with pytest.warns(RuntimeWarning, match="tiny: generation failed"):  # (once: both steps fail)
        episode = run_episode(policy, "highway", 3, EpisodeSettings(n_steps=2))
    assert (
        episode.fallbacks == 2
        and "generation failed: ValueError: broken numbers" in episode.fallback_reasons[0]
    )


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (
            {"anchors": "expert"},
            "anchors must be True, False or a sequence of names, got the string 'expert'",
        ),
        ({"anchors": ["expret"]}, "unknown anchors ['expret']; expected names from"),
        ({"anchors": ["expert", "expert"]}, "anchors ['expert'] given more than once"),
        ({"in_distribution": "merge3"}, "drive_arms: in_distribution must be a sequence of scenario names"),
    ],
)
def test_drive_arms_refuses_bad_anchors_before_loading_any_arm(kwargs, message, tmp_path):
    # A bare "expert" was read letter by letter ("unknown anchor 'e'"), and every anchor error came only after all
    # the arms had loaded: here the arm's folder does not exist, so the anchors' error must come first.
    from drivecode_hf.driving.closed_loop import drive_arms

    with pytest.raises(ValueError, match=re.escape(message)):
        drive_arms({"arm": tmp_path / "missing"}, ["highway"], 1, progress=False, **kwargs)


@pytest.mark.parametrize(
    "in_distribution, message",
    [
        ("merge3", "got the string 'merge3'; write ['merge3'] for one scenario"),
        (("highwya",), "in_distribution: unknown scenarios ['highwya']"),
    ],
)
def test_run_comparison_refuses_in_distribution_names_it_would_misread(in_distribution, message):
    # A bare "merge3" was read as a substring test ("merge" in "merge3"): merge was reported in distribution; a
    # misspelt name made every scenario out of distribution, silently. Both are refused before any episode.
    from drivecode_hf.driving.closed_loop import run_comparison

    with pytest.raises(ValueError, match=re.escape(message)):
        run_comparison([ConstantSpeedPolicy()], ["merge", "merge3"], 1, in_distribution=in_distribution)
    results, _ = run_comparison([ConstantSpeedPolicy()], ["merge", "merge3"], 1, settings=EpisodeSettings(n_steps=1),
                                in_distribution=["merge"], n_bootstrap=10, progress=False)  # fmt: skip
    assert results["settings"]["in_distribution"] == ["merge"]
    assert results["settings"]["out_of_distribution"] == ["merge3"]


def test_combine_comparisons_equals_one_run():
    from drivecode_hf.driving.closed_loop import combine_comparisons, run_comparison

    kw = dict(scenarios=("highway", "merge"), n_episodes=1, seed=2, settings=EpisodeSettings(n_steps=3),
              n_bootstrap=20, progress=False)  # fmt: skip
    together = run_comparison([AnswerPolicy(_state_answer, name="a"), ConstantSpeedPolicy()], **kw)
    parts = [
        run_comparison([AnswerPolicy(_state_answer, name="a")], **kw),
        run_comparison([ConstantSpeedPolicy()], **kw),
    ]
    results, episodes = combine_comparisons(parts)
    assert _comparable(episodes) == _comparable(together[1])
    assert list(results["policies"]) == ["a", "constant"]
    assert results["policies"]["constant"] == together[0]["policies"]["constant"]
    assert results["settings"]["seconds"] == pytest.approx(sum(results["settings"]["seconds_parts"]))
    with pytest.raises(ValueError, match="repeats the policies"):
        combine_comparisons([parts[0], parts[0]])
    other = run_comparison([ExpertPolicy()], **{**kw, "seed": 3})
    with pytest.raises(ValueError, match="seeds"):
        combine_comparisons([parts[0], other])


# --------------------------------------------------------------------------------------------------------------
# The `drive` / `dagger` command lines


@pytest.mark.parametrize(
    "argv, message",
    [
        (["drive", "--threads", "0"], "argument --threads: must be >= 1, got 0"),
        (["drive", "--bootstrap", "0"], "argument --bootstrap: must be >= 1, got 0"),
        (["drive", "--episodes", "-1"], "argument --episodes: must be >= 1, got -1"),
        (["drive", "--steps", "0"], "argument --steps: must be >= 1, got 0"),
        (["drive", "--max-new-tokens", "0"], "argument --max-new-tokens: must be >= 1, got 0"),
        (["drive", "--route-speed", "0"], "argument --route-speed: must be a finite number > 0, got 0"),
        (["drive", "--seed", "-3"], "argument --seed: must be >= 0, got -3"),
        (
            ["dagger", "--checkpoint", "c", "--data", "d", "--output", "o", "--seed", "-1"],
            "argument --seed: must be >= 0, got -1",
        ),  # fmt: skip
        (
            ["dagger", "--checkpoint", "c", "--data", "d", "--output", "o", "--threads", "0"],
            "argument --threads: must be >= 1, got 0",
        ),  # fmt: skip
    ],
)
def test_drive_and_dagger_refuse_bad_option_values(argv, message, capsys):
    from drivecode_hf.cli import build_parser

    with pytest.raises(SystemExit) as exit_info:
        build_parser().parse_args(argv)
    assert exit_info.value.code == 2
    assert f"drivecode {argv[0]}: error: {message}" in capsys.readouterr().err


@pytest.mark.parametrize(
    "device, message",
    [
        ("nonsense", "--device 'nonsense': not a torch device"),
        ("cuda", "--device 'cuda': CUDA is not available"),
        ("cuda:3", "--device 'cuda:3': no such GPU, this machine has 1"),
    ],
)
def test_a_device_this_machine_lacks_is_refused_when_the_command_starts(
    device, message, tmp_path, monkeypatch, capsys
):
    import torch

    from drivecode_hf.cli import main
    from drivecode_hf.driving.cli import check_device

    # The same answers on a CPU-only build and on a GPU machine: no CUDA for `cuda`, one GPU for `cuda:3`.
    monkeypatch.setattr(torch.cuda, "is_available", lambda: device == "cuda:3")
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 1)
    with pytest.raises(ValueError, match=re.escape(message)):
        check_device(device)
    check_device("cpu")
    check_device(None)
    # It parses (documented `--device cuda` commands are valid anywhere) and fails at the start, in one line.
    assert main(["drive", "--device", device, "--output", str(tmp_path / "out")]) == 2
    assert f"drivecode drive: error: {message}" in capsys.readouterr().err


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--scenario", "highway", "highway"], "--scenario: ['highway'] given more than once"),
        (["--scenario", "higway"], "--scenario: unknown scenarios ['higway']; known: ["),
        (["--in-distribution", "higway"], "--in-distribution: unknown scenarios ['higway']"),
        (["--policies", "expert", "expert"], "--policies: ['expert'] given more than once"),
    ],
)
def test_drive_refuses_unknown_or_repeated_scenarios_before_loading_anything(argv, message, tmp_path, capsys):
    from drivecode_hf.cli import main

    assert main(["drive", *argv, "--output", str(tmp_path / "out")]) == 2
    assert f"drivecode drive: error: {message}" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_drive_help_shows_every_default(capsys):
    from drivecode_hf.cli import main

    with pytest.raises(SystemExit) as exit_info:
        main(["drive", "--help"])
    assert exit_info.value.code == 0
    text = " ".join(capsys.readouterr().out.split())
    for shown in (
        "(default: ['highway', 'merge', 'dense', 'merge3'])",
        "their average (default: waypoints)",
        "(tokens) (default: 200)",
    ):
        assert shown in text


def test_collect_arms_keeps_every_checkpoint_and_refuses_clashing_names(tmp_path):
    from drivecode_hf.driving.cli import collect_arms

    def arm(folder, mode):
        folder.mkdir(parents=True)
        (folder / "config.json").write_text(json.dumps({"number_mode": mode} if mode else {}))
        return folder

    a, b = arm(tmp_path / "a", "drivecode"), arm(tmp_path / "b", "drivecode")
    t = arm(tmp_path / "t", "text")
    no_mode = arm(tmp_path / "expert", None)  # no number_mode: named by its folder, a baseline's name
    arms = collect_arms([str(a), str(t), str(b), str(a), str(no_mode)], [])
    assert arms == {"drivecode": a, "text": t, "drivecode-b": b, "expert-expert": no_mode}  # a: driven once
    assert collect_arms([str(a), str(b)], ["other=x"])["other"].name == "x"
    with pytest.raises(
        ValueError, match="--model drivecode=x: the name 'drivecode' is taken by --checkpoint"
    ):
        collect_arms([str(a)], ["drivecode=x"])
    with pytest.raises(ValueError, match="--model expert=x: 'expert' is a baseline's name"):
        collect_arms([], ["expert=x"])
    with pytest.raises(ValueError, match="--model expects NAME=DIR, got 'x'"):
        collect_arms([], ["x"])


def test_drive_command_drives_two_checkpoints_of_one_number_mode(tiny_checkpoint, tmp_path, capsys):
    import shutil

    from drivecode_hf.cli import main

    other = tmp_path / "other"
    shutil.copytree(tiny_checkpoint, other)
    out = tmp_path / "drive"
    argv = ["drive", "--checkpoint", str(tiny_checkpoint), "--checkpoint", str(other), "--policies", "drivecode",
            "drivecode-other", "--episodes", "1", "--steps", "1", "--scenario", "highway", "--max-new-tokens", "2",
            "--bootstrap", "5", "--no-plots", "--output", str(out)]  # fmt: skip
    assert main(argv) == 0
    results = json.loads((out / "results.json").read_text())
    assert list(results["policies"]) == ["drivecode", "drivecode-other"]
    assert results["checkpoints"] == {"drivecode": str(tiny_checkpoint), "drivecode-other": str(other)}
    assert "its drivecode arm is named 'drivecode-other'" in capsys.readouterr().err


def test_drive_records_the_device_and_dtype_each_arm_ran_in(tiny_checkpoint, tmp_path, capsys):
    # Before, neither results.json nor results.md (nor the printed table) said so: a --dtype bfloat16 drive's
    # scores and latencies read like a float32 one's.
    from drivecode_hf.cli import main

    out = tmp_path / "drive"
    argv = ["drive", "--checkpoint", str(tiny_checkpoint), "--policies", "drivecode", "constant", "--episodes", "1",
            "--steps", "1", "--scenario", "highway", "--max-new-tokens", "2", "--bootstrap", "5", "--no-plots",
            "--dtype", "bfloat16", "--output", str(out)]  # fmt: skip
    assert main(argv) == 0
    policies = json.loads((out / "results.json").read_text())["policies"]
    expected = {"device": "cpu", "dtype": "bfloat16", "number_path_dtype": "float32"}
    assert {k: policies["drivecode"].get(k) for k in expected} == expected
    assert "dtype" not in policies["constant"]  # (an anchor runs no model)
    line = "Model arms ran drivecode on cpu in bfloat16 (number path float32)."
    assert line in (out / "results.md").read_text() and line in capsys.readouterr().out


def test_drive_output_must_be_new_empty_or_its_own(tmp_path, capsys):
    from drivecode_hf.cli import main
    from drivecode_hf.data.dataset_io import GENERATOR

    data = tmp_path / "data"
    data.mkdir()
    (data / "meta.json").write_text(json.dumps({"generator": GENERATOR}))
    (data / "train.json").write_text("[]")
    model = tmp_path / "model"
    model.mkdir()
    (model / "config.json").write_text("{}")
    notes = tmp_path / "notes"
    notes.mkdir()
    (notes / "notes.txt").write_text("mine")
    argv = ["drive", "--policies", "constant", "--episodes", "1", "--steps", "1", "--scenario", "highway",
            "--bootstrap", "5", "--output"]  # fmt: skip
    for folder, why in ((data, "is a data folder"), (model, "is a model folder"), (notes, "(notes.txt)")):
        before = sorted(p.name for p in folder.iterdir())
        capsys.readouterr()
        assert main([*argv, str(folder)]) == 2
        err = capsys.readouterr().err
        assert f"drivecode drive: error: --output {folder} " in err and why in err
        assert sorted(p.name for p in folder.iterdir()) == before  # nothing written
    # A new folder, then the same folder again (its own output): replaced, and no stale plot is left behind.
    out = tmp_path / "drive"
    assert main([*argv, str(out)]) == 0
    assert (out / "episode.png").is_file()
    assert main([*argv, str(out), "--no-plots"]) == 0
    assert sorted(p.name for p in out.iterdir()) == ["results.json", "results.md"]
    # Not any results.json and results.md: a demo's kept aside (or a user's) were taken for drive's and replaced.
    kept = tmp_path / "kept"
    kept.mkdir()
    for name, text in (
        ("results.json", '{"settings": {}, "arms": {"drivecode": {}}}'),
        ("results.md", "# mine"),
    ):
        (kept / name).write_text(text)
    for results in ('{"settings": {}, "arms": {"drivecode": {}}}', "not json", "[]"):
        (kept / "results.json").write_text(results)
        assert main([*argv, str(kept)]) == 2
        assert (
            "already holds files `drivecode drive` did not write (results.json, results.md)"
            in capsys.readouterr().err
        )
        assert (kept / "results.json").read_text() == results and (
            kept / "results.md"
        ).read_text() == "# mine"


def test_a_drive_killed_while_writing_does_not_block_the_next_one(tmp_path, capsys):
    # Before, the temporary file of a write killed midway (kill -9, the OOM killer) stayed in --output, and every
    # later `drive` into that folder was refused: "already holds files `drivecode drive` did not write".
    from drivecode_hf.atomic_file import _host, writer_tag
    from drivecode_hf.driving.cli import check_drive_output

    (tmp_path / "results.json").write_text('{"policies": {}}')
    (tmp_path / "results.md").write_text("")
    dead = f"4000000@{_host()}"  # above Linux's largest pid: no such process runs
    left = [f".results.json.{dead}.abcd1234.tmp", f".episode.png.{dead}.0123abcd.tmp.png"]
    for name in left:
        (tmp_path / name).write_text("half")
    check_drive_output(tmp_path)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["results.json", "results.md"]
    err = capsys.readouterr().err
    assert all(name in err for name in left)  # each removal said
    # A writer that still runs (this process) keeps its file, and the folder is refused as before.
    live = tmp_path / f".results.json.{writer_tag()}.abcd1234.tmp"
    live.write_text("half")
    with pytest.raises(FileExistsError, match=r"did not write \(\.results\.json\."):
        check_drive_output(tmp_path)
    assert live.is_file()
