"""highway-env data generation: tiny runs for schema, determinism, episode split and plausible values."""

import json
import math
import warnings

import pytest

pytest.importorskip("highway_env", reason='highway-env is not installed (pip install "drivecode_hf[sim]")')

from drivecode_hf.data import highway as H  # noqa: E402
from drivecode_hf.data.dataset_io import load_driving_dataset  # noqa: E402
from drivecode_hf.data.loaders import validate_rows  # noqa: E402
from drivecode_hf.evaluation.answers import format_answer, parse_answer  # noqa: E402


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    out = tmp_path_factory.mktemp("hw")
    samples = H.generate_dataset(
        out, n_episodes=4, steps_per_episode=10, scenarios=("highway", "merge"), seed=0, progress=False
    )
    return out, samples


def test_schema_and_answers(tiny):
    out, samples = tiny
    validate_rows(samples)
    assert len(samples) == 40
    s = samples[0]
    assert set(s) == {"id", "scenario", "episode", "step", "split", "origin", "conversations", "targets"}
    assert [t["from"] for t in s["conversations"]] == ["human", "gpt"]
    assert set(s["targets"]) == {"speed", "steer", "accel", "waypoints", "action", "justification"}
    for s in samples:
        assert len(s["targets"]["waypoints"]) == 6
        # The answer text is exactly the formatted targets, and parses back to them.
        assert s["conversations"][1]["value"] == format_answer(s["targets"])
        parsed = parse_answer(s["conversations"][1]["value"])
        assert parsed.ok and parsed.speed == s["targets"]["speed"]
        assert s["conversations"][0]["value"].endswith(H.QUESTION)
    assert {s["scenario"] for s in samples} == {"highway", "merge"}
    assert len({s["id"] for s in samples}) == len(samples)


def test_plausible_values(tiny):
    _, samples = tiny
    for s in samples:
        t = s["targets"]
        assert 0 < t["speed"] < 40 and abs(t["accel"]) <= 6.0 and abs(t["steer"]) <= 60.0
        xs = [p[0] for p in t["waypoints"]]
        # Driving forward: each waypoint is further ahead, about speed * 0.5 s apart.
        assert all(b > a for a, b in zip(xs, xs[1:])), xs
        assert xs[0] == pytest.approx(0.5 * t["speed"], rel=0.25)
        # Mostly forward: within 30 degrees of the ego heading (lane changes turn the ego by up to ~12 degrees).
        assert all(abs(y) < 0.6 * x for x, y in t["waypoints"]), t["waypoints"]
    prompt = samples[0]["conversations"][0]["value"]
    assert prompt.startswith("Leader: ") and "Speed history:" in prompt and "vehicles nearby:" in prompt


def test_split_by_episode_and_files(tiny):
    out, samples = tiny
    split_of = {}
    for s in samples:
        assert split_of.setdefault(s["episode"], s["split"]) == s["split"]
    assert sorted(set(split_of.values())) == ["test", "train"]
    meta = json.loads((out / "meta.json").read_text())
    assert meta["counts"]["train"] + meta["counts"]["test"] == len(samples)
    assert not set(meta["counts"]["train_episodes"]) & set(meta["counts"]["test_episodes"])
    ds = load_driving_dataset(out, split="test")
    assert len(ds) == meta["counts"]["test"] and set(ds["split"]) == {"test"}


def test_same_seed_same_json_other_seed_differs(tiny, tmp_path):
    out, _ = tiny
    H.generate_dataset(
        tmp_path, n_episodes=4, steps_per_episode=10, scenarios=("highway", "merge"), seed=0, progress=False
    )
    for name in ("train.json", "test.json", "meta.json"):
        assert (tmp_path / name).read_bytes() == (out / name).read_bytes(), name
    other = H.generate_dataset(None, n_episodes=1, steps_per_episode=5, seed=1, progress=False)
    first = H.generate_dataset(None, n_episodes=1, steps_per_episode=5, seed=0, progress=False)
    assert [s["targets"] for s in other] != [s["targets"] for s in first]


@pytest.mark.parametrize("seed", [-1, 1.5, True])
def test_a_bad_seed_is_refused_before_anything_is_written(tmp_path, seed):
    with pytest.raises(ValueError, match=rf"seed must be an integer >= 0, got {seed!r}"):
        H.generate_dataset(tmp_path / "data", n_episodes=1, steps_per_episode=2, seed=seed, progress=False)
    assert list(tmp_path.iterdir()) == []  # no staging folder left behind


@pytest.mark.parametrize(
    ("counts", "message"),
    [
        ({"n_episodes": 2.5}, "n_episodes must be an integer >= 1, got 2.5"),
        ({"steps_per_episode": 2.5}, "steps_per_episode must be an integer >= 1, got 2.5"),
        ({"n_episodes": True}, "n_episodes must be an integer >= 1, got True"),
        ({"n_episodes": "3"}, "n_episodes must be an integer >= 1, got '3'"),
        ({"steps_per_episode": 0}, "steps_per_episode must be an integer >= 1, got 0"),
    ],
)
def test_bad_episode_or_step_counts_are_named_before_anything_is_written(tmp_path, counts, message):
    # A float failed inside the simulation as "'float' object cannot be interpreted as an integer", naming
    # neither; True drove one episode.
    kwargs = {"n_episodes": 1, "steps_per_episode": 2, **counts}
    with pytest.raises(ValueError, match=f"^generate_dataset: {message}$"):
        H.generate_dataset(tmp_path / "data", progress=False, **kwargs)
    assert list(tmp_path.iterdir()) == []


def test_numpy_counts_seed_fraction_and_interventions_write_the_same_dataset_as_python_numbers(tmp_path):
    # They pass the checks (NumPy integers are integers), but a NumPy seed failed in highway-env's reset ("Seed
    # must be a python integer"), and a NumPy count or fraction only after the whole simulation, writing
    # meta.json ("Object of type int64 is not JSON serializable"): the samples were lost.
    import numpy as np

    kwargs = {"scenarios": ("highway",), "progress": False}
    H.generate_dataset(
        tmp_path / "py", n_episodes=2, steps_per_episode=2, seed=1, test_fraction=0.5, **kwargs
    )
    H.generate_dataset(tmp_path / "np", n_episodes=np.int64(2), steps_per_episode=np.int32(2), seed=np.int64(1),
                       test_fraction=np.float64(0.5), **kwargs)  # fmt: skip
    for name in ("train.json", "test.json", "meta.json", "README.md"):
        assert (tmp_path / "np" / name).read_bytes() == (tmp_path / "py" / name).read_bytes(), name
    # Interventions' settings go into meta.json too ("Object of type float32 is not JSON serializable").
    py = H.Interventions(lead_fraction=0.5, segment_steps=8, gap_range=(6.0, 60.0))
    same = H.Interventions(lead_fraction=np.float32(0.5), segment_steps=np.int64(8),
                           gap_range=(np.float32(6.0), np.float32(60.0)))  # fmt: skip
    H.generate_dataset(tmp_path / "py", n_episodes=1, steps_per_episode=2, interventions=py, **kwargs)
    H.generate_dataset(tmp_path / "np", n_episodes=1, steps_per_episode=2, interventions=same, **kwargs)
    for name in ("train.json", "test.json", "meta.json", "README.md"):
        assert (tmp_path / "np" / name).read_bytes() == (tmp_path / "py" / name).read_bytes(), name


@pytest.mark.parametrize(
    ("scenarios", "message"),
    [
        ("highway", r"scenarios must be a sequence of names, got the string 'highway'; write \['highway'\]"),
        ((), r"no scenarios given"),
        (["highway", "higway"], r"unknown scenarios \['higway'\]"),
        (["highway", "merge", "highway"], r"\['highway'\] given more than once"),
    ],
)
def test_bad_scenarios_are_named_by_every_entry_point(tmp_path, scenarios, message):
    from drivecode_hf.driving.closed_loop import drive_episodes
    from drivecode_hf.driving.dagger import collect_dagger_samples

    calls = {
        "generate_dataset": lambda: H.generate_dataset(
            tmp_path / "data", n_episodes=1, steps_per_episode=2, scenarios=scenarios, progress=False
        ),
        "drive_episodes": lambda: drive_episodes([], scenarios, 1, progress=False),
        "collect_dagger_samples": lambda: collect_dagger_samples(None, scenarios, 1, progress=False),
    }
    for where, call in calls.items():
        with pytest.raises(ValueError, match=f"^{where}: {message}"):
            call()
    assert list(tmp_path.iterdir()) == []


def test_a_test_split_left_empty_by_too_few_episodes_is_warned_about():
    with pytest.warns(UserWarning, match=r"test split will be empty: 2 episode\(s\) over 2 scenario\(s\)"):
        rows = H.generate_dataset(None, n_episodes=2, steps_per_episode=2, progress=False)
    assert {r["split"] for r in rows} == {"train"}
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        H.generate_dataset(None, n_episodes=2, steps_per_episode=2, test_fraction=0.0, progress=False)
        rows = H.generate_dataset(
            None, n_episodes=2, steps_per_episode=2, scenarios=["merge"], progress=False
        )
    assert {r["split"] for r in rows} == {"train", "test"}


def test_a_scenarios_only_episode_is_a_train_episode_whatever_the_test_fraction():
    # With test_fraction > 0.5 it went to test: one episode in all gave a folder of no train rows, without a
    # warning, and merge's one episode of three was tested on but never trained on.
    with pytest.warns(UserWarning, match="test split will be empty"):
        rows = H.generate_dataset(None, n_episodes=1, steps_per_episode=2, test_fraction=0.6, progress=False)
    assert {r["split"] for r in rows} == {"train"}
    rows = H.generate_dataset(None, n_episodes=3, steps_per_episode=2, test_fraction=0.6, progress=False)
    assert sorted({(r["scenario"], r["split"]) for r in rows}) == [
        ("highway", "test"), ("highway", "train"), ("merge", "train")
    ]  # fmt: skip


def test_tracker_prompt_matches_training_prompt():
    samples = H.generate_dataset(
        None, n_episodes=1, steps_per_episode=3, scenarios=("merge",), seed=5, progress=False
    )
    env = H.make_env("merge", seed=5 * 1_000_003 + 0)
    tracker = H.DrivingStateTracker()
    tracker.reset(env)
    prompts = []
    for _ in range(3):
        prompts.append(tracker.prompt())
        env.step(None)
        tracker.update(env)
    assert prompts == [s["conversations"][0]["value"] for s in samples]
    env.close()


def test_lane_relation_across_road_nodes():
    # highway-env cuts a merge road into the roads a -> b -> c -> d: a car in the ego's own lane just past a node
    # is on the next road but in the same lane (the prompt called it "other road", while its Leader sentence,
    # which follows connected lanes, named the very car).
    env = H.make_env("merge", seed=0)
    u = env.unwrapped
    net = u.road.network

    # In the prompt: the ego 5 m before node b (x = 230), a car 20 m ahead in its lane, on the next road.
    ego, other = u.vehicle, next(v for v in u.road.vehicles if v is not u.vehicle)
    for vehicle, x in ((ego, 225.0), (other, 245.0)):
        vehicle.position = net.get_lane(("a", "b", 1)).position(x, 0.0)
        vehicle.heading = 0.0
        vehicle.on_state_update()
    assert ego.lane_index == ("a", "b", 1) and other.lane_index == ("b", "c", 1)
    tracker = H.DrivingStateTracker()
    tracker.reset(env)
    state = tracker.state()
    listed = next(v for v in state["vehicles"] if abs(v["x"] - 20.0) < 1e-6)
    assert listed["relation"] == "same lane" and abs(state["leader"]["gap"] - 20.0) < 1e-6
    assert "same lane (20.0, 0.0) m" in tracker.prompt()

    def rel(ego, other):
        return H._lane_relation(net, ego, other)

    assert rel(("a", "b", 1), ("a", "b", 0)) == "left lane"  # the same road, as before
    assert rel(("a", "b", 1), ("b", "c", 1)) == "same lane"  # the road ahead
    assert rel(("a", "b", 1), ("b", "c", 0)) == "left lane"
    assert rel(("a", "b", 1), ("b", "c", 2)) == "right lane"  # the merge lane begins at b, right of lane 1
    assert rel(("a", "b", 0), ("b", "c", 2)) == "far right lane"
    assert rel(("b", "c", 1), ("a", "b", 1)) == "same lane"  # the road behind
    assert rel(("c", "d", 1), ("b", "c", 2)) == "right lane"  # the merge lane, ended behind
    assert rel(("b", "c", 1), ("k", "b", 0)) == "right lane"  # the ramp ends where the merge lane begins
    assert rel(("a", "b", 1), ("k", "b", 0)) == "other road"  # the ramp beside the ego's road
    assert rel(("a", "b", 1), ("j", "k", 0)) == "other road"
    assert rel(("a", "b", 1), ("c", "d", 1)) == "other road"  # two nodes away
    assert rel(("a", "b", 1), None) == "other road"
    env.close()


def test_make_env_variants():
    env = H.make_env("highway", seed=0, rule_based_ego=False, continuous_actions=True, vehicles_count=5)
    u = env.unwrapped
    assert type(u.vehicle).__name__ != "RecordingIDMVehicle"
    assert type(u.action_type).__name__ == "ContinuousAction"
    tracker = H.DrivingStateTracker()
    tracker.reset(env)
    assert tracker.prompt().startswith("Leader: ")  # works with the controllable (non-IDM) ego too
    action = H.controls_to_action(env, accel=0.0, steer_deg=0.0)
    assert action.shape == (2,) and abs(action).max() < 1e-6
    env.step(action)
    env.close()
    rb = H.make_env("highway", seed=0, vehicles_count=5)
    assert type(rb.unwrapped.vehicle).__name__ == "RecordingIDMVehicle"
    rb.reset(seed=1)  # the wrapper re-installs the rule-based ego after every reset
    assert type(rb.unwrapped.vehicle).__name__ == "RecordingIDMVehicle"
    rb.close()
    with pytest.raises(ValueError, match="unknown scenario"):
        H.make_env("moon", seed=0)


def test_label_rules():
    scene = {
        "lane": ("a", "b", 1),
        "on_merge_lane": False,
        "speed": 25.0,
        "target_speed": 30.0,
        "gap": 20.0,
        "leader_speed": 18.0,
        "merging_nearby": False,
        "interaction": 2.0,
    }
    assert H._label_from_snapshot(scene, -4.0, ("a", "b", 1)) == (
        "The car brakes hard.",
        "It is too close to the car ahead.",
    )
    assert H._label_from_snapshot(scene, 0.0, ("a", "b", 0))[0] == "The car changes to the left lane."
    assert H._label_from_snapshot(scene, 0.0, ("a", "b", 0))[1] == "It passes the slower car ahead."
    clear = {**scene, "leader_speed": None, "gap": math.inf, "interaction": 0.0}
    assert H._label_from_snapshot(clear, 1.0, ("a", "b", 1)) == (
        "The car speeds up.",
        "The road ahead is clear.",
    )
    # Following a road onto the next segment is not a lane change.
    assert H._label_from_snapshot(clear, 0.0, ("b", "c", 2))[0].startswith("The car keeps its lane")


def test_render_writes_frames(tmp_path):
    samples = H.generate_dataset(tmp_path, n_episodes=1, steps_per_episode=2, render=True, progress=False)
    assert len(samples) == 2
    for s in samples:
        assert s["conversations"][0]["value"].startswith("<image>\n")
        (rel,) = s["images"]
        assert (tmp_path / rel).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        import pygame

        pixels = pygame.surfarray.array3d(pygame.image.load(str(tmp_path / rel)))
        assert pixels.shape == (600, 150, 3)
        assert (pixels == (50, 200, 0)).all(axis=-1).any()  # the green ego is drawn (not a black frame)


def test_interventions_place_leaders_push_the_ego_and_never_cut_a_future():
    from drivecode_hf.data.highway import Interventions, situation_counts

    iv = Interventions(lead_fraction=1.0, perturb_fraction=1.0, segment_steps=8)
    kwargs = dict(
        n_episodes=1, steps_per_episode=24, scenarios=("highway",), progress=False, interventions=iv
    )
    samples = H.generate_dataset(None, **kwargs)
    assert samples == H.generate_dataset(None, **kwargs)  # seeded: same arguments, same samples
    # Every 8 steps the scene moves: only steps 0-1 of each 8-step segment keep an unbroken 6-step future.
    assert {s["step"] % 8 for s in samples} <= {0, 1} and samples
    assert situation_counts(samples)["origin"] == {"lead+recovery": len(samples)}
    first = samples[0]["conversations"][0]["value"]
    assert first.startswith("Leader: gap ") and " relative speed " in first
    with pytest.raises(ValueError, match="segment_steps"):
        Interventions(segment_steps=6)
    with pytest.raises(ValueError, match="lead_fraction"):
        Interventions(lead_fraction=1.5)


@pytest.mark.parametrize(
    ("setting", "message"),
    [
        ({"offset_std": -1.0}, r"offset_std must be a finite number >= 0, got -1\.0"),
        ({"heading_std_deg": float("nan")}, r"heading_std_deg must be a finite number >= 0, got nan"),
        (
            {"gap_range": (6.0,)},
            r"gap_range must be two finite numbers \(low, high\), 0 < low <= high; got \(6\.0,\)",
        ),
        ({"gap_range": (-10.0, 5.0)}, r"gap_range must be .*0 < low <= high; got \(-10\.0, 5\.0\)"),
        ({"rel_speed_range": (3.0, -6.0)}, r"rel_speed_range must be .*low <= high; got \(3\.0, -6\.0\)"),
        ({"segment_steps": 12.5}, r"segment_steps must be an integer, got 12\.5"),
    ],
)
def test_bad_intervention_settings_are_named_where_they_are_made(setting, message):
    # They failed inside the simulation naming nothing ("scale < 0", "high - low < 0", a TypeError for a nan
    # heading), or placed leaders behind the ego (gap_range (-10, 5): every state crashed, no sample written).
    from drivecode_hf.data.highway import Interventions

    with pytest.raises(ValueError, match=f"^Interventions: {message}$"):
        Interventions(lead_fraction=1.0, perturb_fraction=1.0, **setting)
    Interventions(gap_range=[6, 60], rel_speed_range=[-6, 3])  # (as meta.json gives them back: lists)


def test_pushed_copies_add_recoveries_to_train_only_and_leave_the_episode_unchanged():
    from drivecode_hf.data.highway import Interventions

    kwargs = dict(
        n_episodes=2, steps_per_episode=12, scenarios=("highway",), test_fraction=0.5, progress=False
    )
    plain = H.generate_dataset(None, **kwargs)
    iv = Interventions(copy_fraction=1.0, offset_std=0.8, heading_std_deg=0.0)
    samples = H.generate_dataset(None, interventions=iv, **kwargs)
    assert samples == H.generate_dataset(None, interventions=iv, **kwargs)  # seeded
    copies = [s for s in samples if s["origin"] == "pushed copy"]
    # The episodes' own samples are exactly the plain ones: a copy never touches the episode.
    assert [s for s in samples if s["origin"] != "pushed copy"] == plain
    assert copies and {s["split"] for s in copies} == {"train"}
    assert all(s["id"].endswith("-copy") for s in copies)
    plain_by_id = {s["id"]: s for s in plain}
    returns = []
    for c in copies:
        validate_rows([c])
        twin = plain_by_id[c["id"].removesuffix("-copy")]  # the episode's own sample at that step
        prompt = c["conversations"][0]["value"]
        offset = float(prompt.split("offset ")[1].split(" m")[0])
        keeps_lane = max(abs(y) for _, y in twin["targets"]["waypoints"]) < 0.5  # no lane change meanwhile
        if keeps_lane and abs(offset) >= 0.3 and " heading 0.0 degrees" in prompt:
            returns.append((offset, c["targets"]["waypoints"][-1][1]))
    # Pushed sideways, the clean expert steers back to the centre line: 3 s later it is about -offset away.
    assert len(returns) >= 2, returns
    for offset, y3 in returns:
        assert abs(y3 + offset) < 0.1 * abs(offset) + 0.1, returns
    with pytest.raises(ValueError, match="copy_fraction"):
        Interventions(copy_fraction=-0.1)


def test_probe_scenes_vary_one_number_and_carry_the_experts_answer():
    from drivecode_hf.data.highway import sensitivity_probe_scenes

    rows = sensitivity_probe_scenes(
        1, scenarios=("highway",), gaps=(8.0, 40.0), rel_speeds=(0.0,), offsets=(0.5,), headings=(-2.0, 2.0)
    )
    gap_rows = [r for r in rows if r["family"] == "gap"]
    assert [r["x"] for r in gap_rows] == [8.0, 40.0]
    assert gap_rows[0]["prompt"].startswith("Leader: gap 8.0 m") and gap_rows[1]["prompt"].startswith(
        "Leader: gap 40.0 m"
    )
    # Only the gap differs between the two prompts' leader items.
    assert (
        gap_rows[0]["prompt"].split("Lane", 1)[1].split("vehicles nearby")[0]
        == gap_rows[1]["prompt"].split("Lane", 1)[1].split("vehicles nearby")[0]
    )
    # The expert slows more for the near leader.
    assert gap_rows[0]["targets"]["speed"] < gap_rows[1]["targets"]["speed"]
    assert all(len(r["targets"]["waypoints"]) == 6 for r in rows)
    # Turned off its lane on the centre line, the prompt says so and the expert's path bends back to the lane.
    heading_rows = {r["x"]: r for r in rows if r["family"] == "heading"}
    assert set(heading_rows) == {-2.0, 2.0}
    for heading, row in heading_rows.items():
        assert f"offset 0.0 m, heading {heading:.1f} degrees" in row["prompt"]
        y3 = row["targets"]["waypoints"][-1][1]
        assert y3 * heading < 0 and abs(y3) > 0.5, (heading, y3)
