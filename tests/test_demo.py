"""`drivecode demo --tiny` end to end (< 2 min): data, three arms, tables, plot, a remote-code checkpoint."""

from __future__ import annotations

import hashlib
import json
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import pytest

pytest.importorskip("highway_env", reason="the demo generates its data with the sim extra (highway-env)")


@pytest.fixture(scope="module")
def demo_dir(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("demo")
    start = time.perf_counter()
    proc = subprocess.run(
        [sys.executable, "-m", "drivecode_hf.cli", "demo", "--tiny", "--output", str(out)],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-4000:]
    out.joinpath("_elapsed").write_text(str(time.perf_counter() - start))
    out.joinpath("_stdout").write_text(proc.stdout)
    return out


def test_tiny_demo_writes_every_artefact(demo_dir: Path):
    results = json.loads((demo_dir / "results.json").read_text())
    assert set(results["arms"]) == {"drivecode", "text", "xval"}
    for arm, metrics in results["arms"].items():
        for key in ("speed_rmse", "steer_rmse", "waypoint_l2", "parse_failures", "n", "mean_decode_steps"):
            assert key in metrics, (arm, key)
        assert metrics["n"] == results["data"]["n_eval"] > 0
    assert set(results["paired"]) == {"drivecode_vs_text", "drivecode_vs_xval"}
    for arm, groups in results["by_origin"].items():  # every evaluated sample in exactly one group
        assert sum(g["n"] for g in groups.values()) == results["data"]["n_eval"], arm
    assert (demo_dir / "results.md").read_text().startswith("# DriveCode demo results")
    assert "## Errors by situation" in (demo_dir / "results.md").read_text()
    assert (demo_dir / "trajectories.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    stdout = (demo_dir / "_stdout").read_text()
    assert "Control signals" in stdout and "Paired bootstrap" in stdout  # the tables are printed
    # The last line names every artefact written, the closed-loop plot too.
    assert (demo_dir / "episodes.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    wrote = stdout.strip().splitlines()[-1]
    for name in ("results.json", "results.md", "trajectories.png", "episodes.png", "checkpoint"):
        assert str(demo_dir / name) in wrote, (name, wrote)
    # A guard against a blow-up, not a benchmark: 50-90 s on an idle 2-core machine, 161 s seen in one CI run on a
    # slow one (the whole suite took 1.6x its usual time there).
    assert float((demo_dir / "_elapsed").read_text()) < 240


def test_tiny_demo_checkpoint_is_hub_ready(demo_dir: Path):
    ckpt = demo_dir / "checkpoint"
    names = {p.name for p in ckpt.iterdir()}
    assert {"config.json", "model.safetensors", "README.md", "modeling_drivecode.py", "processing_drivecode.py",
            "pipeline_drivecode.py"} <= names  # fmt: skip
    from huggingface_hub import ModelCard
    from huggingface_hub.utils import validate_repo_id

    card = ModelCard.load(ckpt / "README.md")  # huggingface_hub parses the metadata and the model-index
    assert card.data.library_name == "transformers" and card.data.pipeline_tag == "text-generation"
    for repo_id in [card.data.base_model, *(card.data.datasets or [])]:
        if repo_id is not None:  # a model trained from scratch declares no base_model
            validate_repo_id(repo_id)
    assert "null" not in card.content.split("\n---", 1)[0] and "never" in card.text.lower()
    speed = json.loads((demo_dir / "results.json").read_text())["arms"]["drivecode"]["speed_rmse"]
    # The card carries the measured number, or leaves it out of model-index when no answer parsed.
    reported = {r.metric_name: r.metric_value for r in card.data.eval_results or []}
    assert reported.get("speed RMSE (m/s)") == (None if speed is None else round(speed, 4))
    assert "custom_pipelines" in json.loads((ckpt / "config.json").read_text())


def test_tiny_demo_checkpoint_runs_in_a_pipeline_without_the_package(demo_dir: Path):
    from _helpers_subprocess import run_without_drivecode

    prompt = json.loads((demo_dir / "work" / "data" / "test.json").read_text())[0]["conversations"][0][
        "value"
    ]
    code = f"""
        import json
        from transformers import pipeline
        driver = pipeline(model={str(demo_dir / "checkpoint")!r}, trust_remote_code=True)
        out = driver({prompt!r}, max_new_tokens=40)
        print("RESULT", json.dumps(out))
    """
    proc = run_without_drivecode(code)
    result = json.loads(proc.stdout.split("RESULT", 1)[1])
    result = result[0] if isinstance(result, list) else result
    assert isinstance(result["generated_text"], str) and isinstance(result["numbers"], list)


def test_the_model_cards_example_asks_a_held_out_prompt_and_runs_as_written(demo_dir: Path):
    from _helpers_card import card_example_prompt, card_snippet
    from _helpers_subprocess import run_without_drivecode
    from huggingface_hub import ModelCard

    card = ModelCard.load(demo_dir / "checkpoint" / "README.md")
    # The prompt of the example is the first held-out sample's, in the data's own format.
    held_out = json.loads((demo_dir / "work" / "data" / "test.json").read_text())[0]
    assert card_example_prompt(card.text) == held_out["conversations"][0]["value"]
    # The snippet as written, with the folder for the Hub id, in a process without drivecode_hf.
    proc = run_without_drivecode(
        card_snippet(card.text).replace("PATH_OR_REPO", str(demo_dir / "checkpoint"))
    )
    # Asked as a chat, the answer is in the trained format (a bare string, without the template, was not).
    assert proc.stdout.lstrip().startswith("Speed:"), proc.stdout[:500]


def test_resume_reuses_the_finished_arm_runs_and_gives_the_same_tables(demo_dir: Path):
    before = json.loads((demo_dir / "results.json").read_text())
    proc = subprocess.run(
        [sys.executable, "-m", "drivecode_hf.cli", "demo", "--tiny", "--output", str(demo_dir), "--resume"],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-4000:]
    assert (
        "reusing 3 finished arm run(s)" in proc.stdout
        and "training, evaluating, probing and driving 0 arm runs" in proc.stdout
    )
    after = json.loads((demo_dir / "results.json").read_text())
    for arm in ("drivecode", "text", "xval"):
        for key in ("speed_rmse", "steer_rmse", "waypoint_l2", "parse_failures"):
            assert after["arms"][arm][key] == before["arms"][arm][key], (arm, key)
        # (each run records the probe its answers are to: the probe generated again is the same)
        saved = json.loads((demo_dir / "work" / "arms" / f"{arm}.json").read_text())
        probe = hashlib.sha256((demo_dir / "work" / "probe.json").read_bytes()).hexdigest()
        assert saved["probe_sha256"] == probe, arm
    assert (
        after["closed_loop"]["drivecode"]["driving_score"]
        == before["closed_loop"]["drivecode"]["driving_score"]
    )


def test_resume_with_other_closed_loop_settings_drives_the_trained_arms_again(demo_dir: Path, tmp_path):
    # Before, the closed-loop settings were part of the one fingerprint: `--resume --drive-episodes 1` retrained
    # every arm. Now the trained weights, answers and probe are reused and only the closed loop runs again.
    import shutil

    from drivecode_hf.demo import DemoSettings, arm_run_fingerprint

    out = tmp_path / "demo"
    shutil.copytree(demo_dir, out)
    before = json.loads((out / "results.json").read_text())
    weights = (out / "work" / "arms" / "text" / "model.safetensors").read_bytes()
    proc = subprocess.run(
        [sys.executable, "-m", "drivecode_hf.cli", "demo", "--tiny", "--output", str(out), "--resume",
         "--drive-episodes", "1"],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-4000:]
    assert "reusing the weights, answers and probe of 3 arm run(s)" in proc.stdout
    assert "training, evaluating, probing and driving 0 arm runs" in proc.stdout
    assert (out / "work" / "arms" / "text" / "model.safetensors").read_bytes() == weights
    after = json.loads((out / "results.json").read_text())
    for arm in ("drivecode", "text", "xval"):
        for key in ("speed_rmse", "steer_rmse", "waypoint_l2", "parse_failures"):
            assert after["arms"][arm][key] == before["arms"][arm][key], (arm, key)
    scenarios = len(DemoSettings.tiny().closed_loop_scenarios)
    assert before["closed_loop"]["drivecode"]["n_episodes"] == 2 * scenarios
    assert (
        after["closed_loop"]["drivecode"]["n_episodes"]
        == scenarios
        == after["closed_loop"]["expert"]["n_episodes"]
    )
    # The result now carries the new settings' fingerprint: the next `--resume` with them reuses it whole.
    files = json.loads((out / "work" / "data" / "meta.json").read_text())["files"]
    one = replace(DemoSettings.tiny(), closed_loop_episodes=1)
    saved = json.loads((out / "work" / "arms" / "xval.json").read_text())
    assert saved["fingerprint"] == arm_run_fingerprint(one, files, "xval", 0)
    assert len(saved["closed_loop_episodes"]) == scenarios


def test_the_training_fingerprint_leaves_out_only_the_closed_loop_settings():
    from drivecode_hf.demo import CLOSED_LOOP_SETTINGS, DemoSettings, arm_run_fingerprint

    files, tiny = {"train.json": {"sha256": "a"}}, DemoSettings.tiny()
    train = arm_run_fingerprint(tiny, files, "drivecode", 0, closed_loop=False)
    assert train != arm_run_fingerprint(tiny, files, "drivecode", 0)
    for other in (replace(tiny, closed_loop_episodes=5), replace(tiny, closed_loop_steps=3),
                  replace(tiny, closed_loop_scenarios=("merge",)), replace(tiny, closed_loop_seed=1)):  # fmt: skip
        assert arm_run_fingerprint(other, files, "drivecode", 0, closed_loop=False) == train
        assert arm_run_fingerprint(other, files, "drivecode", 0) != arm_run_fingerprint(
            tiny, files, "drivecode", 0
        )
    assert len(CLOSED_LOOP_SETTINGS) == 4
    for other in (replace(tiny, max_new_tokens=50), replace(tiny, probe_scenes=1), replace(tiny, seed=1)):
        assert arm_run_fingerprint(other, files, "drivecode", 0, closed_loop=False) != train


def test_resume_retrains_when_the_settings_differ():
    from drivecode_hf.demo import DemoSettings, arm_run_fingerprint

    files = {"train.json": {"sha256": "a"}}
    base = arm_run_fingerprint(DemoSettings.tiny(), files, "drivecode", 0)
    assert base == arm_run_fingerprint(DemoSettings.tiny(), files, "drivecode", 0)
    assert base == arm_run_fingerprint(
        replace(DemoSettings.tiny(), jobs=1, train_seeds=5), files, "drivecode", 0
    )
    tiny = DemoSettings.tiny()
    longer = replace(tiny, train=replace(tiny.train, max_steps=tiny.train.max_steps + 1))
    assert base != arm_run_fingerprint(longer, files, "drivecode", 0)
    assert base != arm_run_fingerprint(tiny, {"train.json": {"sha256": "b"}}, "drivecode", 0)
    assert (
        base
        != arm_run_fingerprint(tiny, files, "drivecode", 1)
        != arm_run_fingerprint(tiny, files, "text", 1)
    )


def _saved_run(work: Path, arm: str, **fields) -> dict:
    """A finished arm run of `DemoSettings.tiny()` on fake data in `work` (its result and its folder), as `_run_arm`
    leaves it, with `fields` (e.g. `code`) in its result."""
    from drivecode_hf.demo import DemoSettings, arm_run_fingerprint

    files = {"train.json": {"sha256": "a"}}
    (work / "data").mkdir(parents=True, exist_ok=True)
    (work / "data" / "meta.json").write_text(json.dumps({"files": files}))
    (work / "arms" / arm).mkdir(parents=True)
    tiny = DemoSettings.tiny()
    saved = {
        "arm": arm,
        "texts": ["Speed: 1"],
        "fingerprint": arm_run_fingerprint(tiny, files, arm, 0),
        "train_fingerprint": arm_run_fingerprint(tiny, files, arm, 0, closed_loop=False),
        **fields,
    }
    (work / "arms" / f"{arm}.json").write_text(json.dumps(saved))
    return saved


def test_resume_refuses_an_arm_run_made_by_other_code(tmp_path, capsys):
    # Before, the fingerprint held the settings and data only: after an upgrade or a `git pull`, `--resume` reused
    # the arms' results made by the old code beside anchors run by the new one, and the tables mixed them silently.
    from drivecode_hf.code_version import code_fingerprint
    from drivecode_hf.demo import DemoSettings, _arm_runs

    tiny, now = DemoSettings.tiny(), code_fingerprint()
    same = tmp_path / "same"
    saved = _saved_run(same, "drivecode", code=now)
    assert _arm_runs(same, tiny, [("drivecode", 0)], resume=True) == {("drivecode", 0): saved}

    older = {**now, "source_sha256": "0" * 64, "transformers": "5.23.0"}
    other = tmp_path / "other"
    saved = _saved_run(other, "drivecode", code=older)
    with pytest.raises(ValueError) as err:
        _arm_runs(other, tiny, [("drivecode", 0)], resume=True)
    message = str(err.value)
    assert f"1 saved arm run(s) in {other / 'arms'} were made by other code" in message
    assert "drivecode (drivecode_hf source 000000000000 -> " in message
    assert f"transformers 5.23.0 -> {now['transformers']}" in message
    assert "with --overwrite instead of --resume" in message and "--reuse-other-code" in message
    assert (other / "arms" / "drivecode.json").is_file()  # refused before anything is replaced
    # Opted in, it is reused, and stderr says so.
    capsys.readouterr()
    runs = _arm_runs(other, tiny, [("drivecode", 0)], resume=True, reuse_other_code=True)
    assert runs == {("drivecode", 0): saved}
    assert "reusing 1 arm run(s) made by other code" in capsys.readouterr().err

    # A run saved before runs recorded their code is not taken for this code's either.
    unknown = tmp_path / "unknown"
    _saved_run(unknown, "text")
    with pytest.raises(ValueError, match=r"text \(code not recorded"):
        _arm_runs(unknown, replace(tiny, arms=("text",)), [("text", 0)], resume=True)
    # Nor is one to be driven again (trained alike, other closed-loop settings): its weights are the other code's.
    redrive = tmp_path / "redrive"
    _saved_run(redrive, "xval", code=older)
    with pytest.raises(ValueError, match="made by other code"):
        _arm_runs(redrive, replace(tiny, arms=("xval",), closed_loop_steps=3), [("xval", 0)], resume=True)


def test_resume_does_not_pair_saved_probe_answers_with_other_probe_rows(tmp_path, monkeypatch):
    # Before, the fingerprint did not cover probe.json: with --reuse-other-code, a run saved with other code's
    # probe scenes was reused and its probe answers paired with this call's probe rows (caught only when the counts
    # differed). Now a run records its probe's digest; one to another probe is trained again.
    import drivecode_hf.demo as demo
    from drivecode_hf.code_version import code_fingerprint

    older = {**code_fingerprint(), "source_sha256": "0" * 64}
    probe = json.dumps([{"prompt": "gap 8 m", "x": 8.0}])
    digest = hashlib.sha256(probe.encode()).hexdigest()
    tiny = replace(demo.DemoSettings.tiny(), arms=("drivecode", "text", "xval"), jobs=1)
    tasks = [("drivecode", 0), ("text", 0), ("xval", 0)]
    work = tmp_path / "work"
    _saved_run(work, "drivecode", code=older, probe_sha256=digest)
    _saved_run(work, "text", code=older, probe_sha256=hashlib.sha256(b"[]").hexdigest())
    _saved_run(work, "xval", code=older)  # saved before runs recorded their probe: reused as before
    (work / "probe.json").write_text(probe)
    monkeypatch.setattr(demo, "_run_arm", lambda arm, *args: {"arm": arm, "trained": True})
    # (a finished run trained again replaces it: only with --overwrite, as a run of other settings)
    with pytest.raises(
        ValueError, match=r"text \(its probe answers are to other probe scenes .* add --overwrite"
    ):
        demo._arm_runs(work, tiny, tasks, resume=True, reuse_other_code=True)
    runs = demo._arm_runs(work, tiny, tasks, resume=True, reuse_other_code=True, overwrite=True)
    assert [bool(runs[task].get("trained")) for task in tasks] == [False, True, False]


def test_resume_refuses_other_code_before_it_generates_the_data_again(tmp_path, monkeypatch):
    # Before, `demo --resume` generated the data, the probe and the tokenizer again (a minute of the full demo's,
    # rewriting work/data) and only then refused the saved runs made by other code.
    import drivecode_hf.data
    from drivecode_hf.code_version import code_fingerprint
    from drivecode_hf.demo import DemoSettings, run_demo

    older = {**code_fingerprint(), "transformers": "5.23.0"}
    _saved_run(tmp_path / "work", "drivecode", code=older)
    before = {p: p.read_bytes() for p in tmp_path.rglob("*") if p.is_file()}

    def generate(*args, **kwargs):
        raise AssertionError("the data was generated before the refusal")

    monkeypatch.setattr(drivecode_hf.data, "generate_dataset", generate)
    tiny = replace(DemoSettings.tiny(), arms=("drivecode",))
    with pytest.raises(ValueError, match=r"1 saved arm run\(s\) .* were made by other code"):
        run_demo(tmp_path, tiny, progress=False, resume=True)
    assert {p: p.read_bytes() for p in tmp_path.rglob("*") if p.is_file()} == before
    # Without --resume, the finished run is not trained again over without --overwrite (refused first too).
    with pytest.raises(
        FileExistsError, match=r"holds 1 arm run\(s\) an earlier call finished .* resume=True"
    ):
        run_demo(tmp_path, tiny, progress=False)
    assert {p: p.read_bytes() for p in tmp_path.rglob("*") if p.is_file()} == before
    # Opted in (--reuse-other-code), or with --overwrite, it goes on to generate the data.
    for kwargs in ({"resume": True, "reuse_other_code": True}, {"overwrite": True}):
        with pytest.raises(AssertionError, match="generated before"):
            run_demo(tmp_path, tiny, progress=False, **kwargs)


def test_resume_refuses_to_replace_a_finished_arm_run_made_with_other_settings(tmp_path, monkeypatch, capsys):
    # Before, `demo --resume --steps 400` over runs of 320 steps (or any other setting, or other data) trained every
    # such run again, deleting the finished one first, without a word: the only line was "[2/5] training ... 3 arm
    # runs". Now --resume refuses, naming each run and what differs (old -> new), before the data is generated
    # again; with --overwrite each is named as it is replaced. An unchanged --resume reuses it silently as before.
    import drivecode_hf.data
    import drivecode_hf.demo as demo
    from drivecode_hf.code_version import code_fingerprint
    from drivecode_hf.evaluation.report import json_safe

    tiny = replace(demo.DemoSettings.tiny(), arms=("drivecode",), jobs=1)
    longer = replace(tiny, train=replace(tiny.train, max_steps=400, learning_rate=1e-3))
    files = {"train.json": {"sha256": "a"}}
    work = tmp_path / "work"
    recorded = dict(
        code=code_fingerprint(), settings=demo._fingerprint_settings(tiny.to_dict()), data_files=files
    )
    saved = _saved_run(work, "drivecode", **recorded)
    trained = []
    monkeypatch.setattr(demo, "_run_arm", lambda arm, *args: trained.append(arm) or {"arm": arm, "new": True})
    tasks = [("drivecode", 0)]
    assert demo._arm_runs(work, tiny, tasks, resume=True) == {("drivecode", 0): saved}  # unchanged: reused
    assert "replacing" not in capsys.readouterr().out
    differs = r"drivecode \(train.learning_rate 0.004 -> 0.001; --steps 320 -> 400\)"
    with pytest.raises(ValueError, match=r"1 finished arm run\(s\) .* other settings or data .*: " + differs):
        demo._arm_runs(work, longer, tasks, resume=True)
    assert not trained and (work / "arms" / "drivecode.json").is_file()
    # Refused before the data is generated again (run_demo), as the other code's runs are.
    before = {p: p.read_bytes() for p in tmp_path.rglob("*") if p.is_file()}

    def generate(*args, **kwargs):
        raise AssertionError("the data was generated before the refusal")

    monkeypatch.setattr(drivecode_hf.data, "generate_dataset", generate)
    with pytest.raises(
        ValueError, match=r"add --overwrite \(run_demo\(..., overwrite=True\)\) to train them"
    ):
        demo.run_demo(tmp_path, longer, progress=False, resume=True)
    assert {p: p.read_bytes() for p in tmp_path.rglob("*") if p.is_file()} == before
    with pytest.raises(AssertionError, match="generated before"):  # --resume --overwrite goes on
        demo.run_demo(tmp_path, longer, progress=False, resume=True, overwrite=True)
    # Other data (the same settings): named too.
    other_data = {"train.json": {"sha256": "b"}, "test.json": {"sha256": "c"}}
    (work / "data" / "meta.json").write_text(json.dumps({"files": other_data}))
    with pytest.raises(ValueError, match=r"drivecode \(the data \(test.json, train.json in work/data\)\)"):
        demo._arm_runs(work, tiny, tasks, resume=True)
    (work / "data" / "meta.json").write_text(json.dumps({"files": files}))
    # A run saved before runs recorded their settings: named from results.json's where they reproduce its
    # fingerprint, else said so.
    unrecorded = {k: v for k, v in saved.items() if k not in ("settings", "data_files")}
    (work / "arms" / "drivecode.json").write_text(json.dumps(unrecorded))
    with pytest.raises(
        ValueError, match=r"drivecode \(other settings or data \(which, the run does not record"
    ):
        demo._arm_runs(work, longer, tasks, resume=True)
    (tmp_path / "results.json").write_text(json.dumps({"settings": json_safe(tiny.to_dict()), "arms": {}}))
    with pytest.raises(ValueError, match=differs):
        demo._arm_runs(work, longer, tasks, resume=True)
    capsys.readouterr()
    assert demo._arm_runs(work, longer, tasks, resume=True, overwrite=True) == {
        ("drivecode", 0): {"arm": "drivecode", "new": True}
    }
    out = capsys.readouterr().out
    assert (
        "replacing the finished arm run drivecode (--overwrite): train.learning_rate 0.004 -> 0.001; --steps 320 -> 400"
        in out
    )


def test_the_code_digest_covers_every_source_file_in_a_stable_order(tmp_path):
    from drivecode_hf.code_version import code_differences, code_fingerprint, source_digest

    (tmp_path / "sub").mkdir()
    (tmp_path / "a.py").write_text("x = 1\n")
    (tmp_path / "sub" / "b.py").write_text("y = 2\n")
    (tmp_path / "notes.md").write_text("not code")
    first = source_digest(tmp_path)
    assert first == source_digest(tmp_path)
    (tmp_path / "notes.md").write_text("still not code")
    assert source_digest(tmp_path) == first
    (tmp_path / "sub" / "b.py").write_text("y = 3\n")
    assert source_digest(tmp_path) != first
    now = code_fingerprint()
    assert set(now) == {"drivecode_hf", "source_sha256", "torch", "transformers", "highway-env"}
    assert code_differences(dict(now), now) == []
    assert code_differences({**now, "torch": None}, now) == [f"torch not installed -> {now['torch']}"]
    older = {k: v for k, v in now.items() if k != "highway-env"}
    assert code_differences(older, now) == [f"highway-env not recorded -> {now['highway-env']}"]


def test_reuse_other_code_needs_resume(tmp_path, capsys):
    from drivecode_hf.cli import main

    assert main(["demo", "--tiny", "--output", str(tmp_path / "out"), "--reuse-other-code"]) == 2
    assert (
        "--reuse-other-code reuses the arm runs of an earlier call: it needs --resume"
        in capsys.readouterr().err
    )
    assert not (tmp_path / "out").exists()


def _fake_arm_runs(work, settings, tasks, resume, reuse_other_code=False, overwrite=False):
    """`demo._arm_runs` without training: every arm answers the reference answers, drives no episode."""
    from drivecode_hf.code_version import code_fingerprint

    test = json.loads((work / "data" / "test.json").read_text())[: settings.max_eval_samples]
    texts = [s["conversations"][1]["value"] for s in test]
    run = {"texts": texts, "probe_texts": [], "closed_loop_episodes": [], "decode_steps": [1] * len(texts),
           "generation_seconds": 1.0, "train_seconds": 1.0, "final_train_loss": 0.1, "parameters": 1000,
           "mean_tokens_per_sample": 10.0, "code": code_fingerprint()}  # fmt: skip
    return {task: dict(run) for task in tasks}


def test_the_demo_puts_its_plots_in_place_only_after_results_json(tmp_path, monkeypatch):
    # Before, trajectories.png and episodes.png were drawn in place before results.json was written: an interruption
    # in between (or a failing write) left this run's plots beside the earlier run's results.
    import drivecode_hf.demo as demo

    monkeypatch.setattr(demo, "_arm_runs", _fake_arm_runs)
    monkeypatch.setattr(demo, "_write_checkpoint", lambda *args: None)
    tiny = replace(demo.DemoSettings.tiny(), arms=("drivecode",), probe_scenes=0, closed_loop_episodes=1,
                   closed_loop_steps=2, closed_loop_scenarios=("highway",), n_bootstrap=10)  # fmt: skip
    first = demo.run_demo(tmp_path, tiny, progress=False)
    assert first["reused_other_code"] is None and first["code"]["source_sha256"]
    # (marked: this data and these answers may draw the same bytes again)
    plots = {name: f"the earlier run's {name}".encode() for name in ("trajectories.png", "episodes.png")}
    for name, data in plots.items():
        assert (tmp_path / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        (tmp_path / name).write_bytes(data)
    results = (tmp_path / "results.json").read_text()

    real = demo.write_text_atomic

    def full_disk(path, text):
        if Path(path).name == "results.json":
            raise OSError(28, "No space left on device", str(path))
        real(path, text)

    monkeypatch.setattr(demo, "write_text_atomic", full_disk)
    with pytest.raises(OSError, match="No space left"):
        demo.run_demo(tmp_path, replace(tiny, closed_loop_steps=3), progress=False)
    assert {
        name: (tmp_path / name).read_bytes() for name in plots
    } == plots  # the earlier run's, as its results
    assert (tmp_path / "results.json").read_text() == results
    assert not [p.name for p in tmp_path.iterdir() if p.name.endswith(".tmp.png")]  # no staged plot left

    # A plot that fails to draw is a warning, not the loss of the results; the earlier run's plot goes.
    monkeypatch.setattr(demo, "write_text_atomic", real)

    def broken(*args, **kwargs):
        raise RuntimeError("no display")

    monkeypatch.setattr(demo, "plot_closed_loop", broken)
    with pytest.warns(RuntimeWarning, match=r"episodes.png not drawn \(RuntimeError: no display\)"):
        demo.run_demo(tmp_path, replace(tiny, closed_loop_steps=3), progress=False)
    assert json.loads((tmp_path / "results.json").read_text())["settings"]["closed_loop_steps"] == 3
    assert not (tmp_path / "episodes.png").exists() and (tmp_path / "trajectories.png").is_file()
    assert not [p.name for p in tmp_path.iterdir() if p.name.endswith(".tmp.png")]


def test_an_interrupted_demo_leaves_no_checkpoint_beside_results_it_does_not_describe(tmp_path, monkeypatch):
    # Before, checkpoint/ (and its model card) was replaced in place before results.json was written: a Ctrl-C in
    # between left the earlier run's results.json, results.md and plots beside this run's checkpoint.
    import drivecode_hf.demo as demo

    def write_checkpoint(arm_dir, folder, results):  # a checkpoint whose card names its run
        folder.mkdir()
        (folder / "config.json").write_text("{}")
        (folder / "README.md").write_text(f"n_bootstrap {results['settings']['n_bootstrap']}")

    monkeypatch.setattr(demo, "_arm_runs", _fake_arm_runs)
    monkeypatch.setattr(demo, "_write_checkpoint", write_checkpoint)
    tiny = replace(demo.DemoSettings.tiny(), arms=("drivecode",), probe_scenes=0, closed_loop_episodes=0,
                   n_bootstrap=10)  # fmt: skip
    demo.run_demo(tmp_path, tiny, progress=False)
    (tmp_path / "checkpoint" / "notes.txt").write_text("mine")
    results = (tmp_path / "results.json").read_text()

    real = demo.write_text_atomic

    def interrupted(path, text):
        if Path(path).name == "results.json":
            raise KeyboardInterrupt
        real(path, text)

    monkeypatch.setattr(demo, "write_text_atomic", interrupted)
    with pytest.raises(KeyboardInterrupt):
        demo.run_demo(tmp_path, replace(tiny, n_bootstrap=11), progress=False)
    assert (tmp_path / "results.json").read_text() == results
    assert (tmp_path / "checkpoint" / "README.md").read_text() == "n_bootstrap 10"  # the results' checkpoint
    assert not [p.name for p in tmp_path.iterdir() if p.name.startswith(".checkpoint")]  # none staged left
    monkeypatch.setattr(demo, "write_text_atomic", real)
    demo.run_demo(tmp_path, replace(tiny, n_bootstrap=11), progress=False)
    assert (tmp_path / "checkpoint" / "README.md").read_text() == "n_bootstrap 11"
    assert (
        tmp_path / "checkpoint" / "notes.txt"
    ).read_text() == "mine"  # kept, as save_drivecode_folder keeps it
    assert not [p.name for p in tmp_path.iterdir() if p.name.startswith(".checkpoint")]


def test_results_name_the_arm_runs_reused_from_other_code(tmp_path, monkeypatch):
    import drivecode_hf.demo as demo

    def older_runs(*args, **kwargs):
        runs = _fake_arm_runs(*args, **kwargs)
        runs[("drivecode", 0)]["code"] = {**runs[("drivecode", 0)]["code"], "transformers": "5.23.0"}
        return runs

    monkeypatch.setattr(demo, "_arm_runs", older_runs)
    monkeypatch.setattr(demo, "_write_checkpoint", lambda *args: None)
    tiny = replace(demo.DemoSettings.tiny(), arms=("drivecode",), probe_scenes=0, closed_loop_episodes=0,
                   n_bootstrap=10)  # fmt: skip
    with pytest.raises(ValueError, match="needs resume"):
        demo.run_demo(tmp_path, tiny, progress=False, reuse_other_code=True)
    results = demo.run_demo(tmp_path, tiny, progress=False, resume=True, reuse_other_code=True)
    now = results["code"]["transformers"]
    assert results["reused_other_code"] == {"drivecode": [f"transformers 5.23.0 -> {now}"]}
    assert (
        json.loads((tmp_path / "results.json").read_text())["reused_other_code"]
        == results["reused_other_code"]
    )
    assert "**Mixed code:** arm runs made by other code" in (tmp_path / "results.md").read_text()
    assert f"drivecode (transformers 5.23.0 -> {now})" in (tmp_path / "results.md").read_text()


def test_extra_train_rows_join_the_generated_train_split(tmp_path):
    # `--extra-data` (e.g. a `drivecode dagger` folder made from the same data) adds only the rows the generated
    # data lacks, rewrites the demo's data folder consistently, and refuses a folder that adds nothing.
    from drivecode_hf.data.dataset_io import finish_dataset_write, load_driving_dataset, start_dataset_write
    from drivecode_hf.data.highway import generate_dataset
    from drivecode_hf.demo import _add_train_rows

    data = tmp_path / "data"
    samples = generate_dataset(
        data, n_episodes=2, steps_per_episode=3, scenarios=("highway",), progress=False
    )
    meta = json.loads((data / "meta.json").read_text())
    # DAgger rows carry their own env seeds (40000+), so their ids name no generated episode.
    new = [
        {**s, "id": s["id"].replace("-s0-", "-s40000-", 1) + "-dagger", "origin": "dagger", "split": "train"}
        for s in samples[:2]
    ]
    extra = tmp_path / "extra"
    finish_dataset_write(start_dataset_write(extra), extra, samples + new, meta)
    combined = _add_train_rows(data, samples, extra)
    assert [s["id"] for s in combined] == [s["id"] for s in samples + new]
    reloaded = load_driving_dataset(data)  # its meta.json matches the rewritten files
    n_train = sum(s["split"] == "train" for s in samples)
    assert len(reloaded["train"]) == n_train + 2 and reloaded["train"]["origin"].count("dagger") == 2
    assert json.loads((data / "meta.json").read_text())["extra_train"]["rows"] == 2
    with pytest.raises(ValueError, match="adds no train row"):
        _add_train_rows(data, combined, extra)
    # More states of an episode the demo tests on would leak the test split into training.
    test_row = next(s for s in samples if s["split"] == "test")
    leaky = tmp_path / "leaky"
    leak = {**test_row, "id": test_row["id"].rsplit("-t", 1)[0] + "-t0099", "split": "train"}
    finish_dataset_write(start_dataset_write(leaky), leaky, [*samples, leak], meta)
    with pytest.raises(ValueError, match="episodes the demo tests on"):
        _add_train_rows(data, combined, leaky)
    # DAgger rows labelled on an episode the closed loop drives (env seed 10000 + 1) would be its evaluation.
    driven = {("highway", 10_000 + e) for e in range(3)}
    assert len(_add_train_rows(data, samples, extra, driven)) == len(samples) + 2  # 40000+: not driven
    on_eval = tmp_path / "on_eval"
    rows = [{**r, "id": r["id"].replace("-s40000-", "-s10000-")} for r in new]
    finish_dataset_write(start_dataset_write(on_eval), on_eval, samples + rows, meta)
    with pytest.raises(
        ValueError, match=r"2 DAgger rows of episodes the closed loop drives \(first: highway-s10000-"
    ):
        _add_train_rows(data, samples, on_eval, driven)
    (extra / "train.json").write_text("[]")  # a folder whose files no longer match its meta.json is refused
    with pytest.raises(ValueError, match="does not match meta.json"):
        _add_train_rows(data, samples, extra)
    # A hand-made LLaVA folder: int ids (valid there) are read as strings; a row without an id is named. Before,
    # both failed inside the episode check with a TypeError / KeyError.
    plain = tmp_path / "plain"
    plain.mkdir()
    (plain / "train.json").write_text(json.dumps([{**new[0], "id": 12345}]))
    assert _add_train_rows(data, samples, plain)[-1]["id"] == "12345"
    (plain / "train.json").write_text(json.dumps([{k: v for k, v in new[0].items() if k != "id"}]))
    with pytest.raises(ValueError, match=r"plain/train.json: row 0 has no 'id'"):
        _add_train_rows(data, samples, plain)


@pytest.mark.slow
def test_a_rerun_without_the_closed_loop_removes_the_earlier_runs_episode_plot(tmp_path):
    # Before, `--drive-episodes 0` into an earlier output folder left that run's episodes.png beside new tables.
    from drivecode_hf.demo import DemoSettings, run_demo

    tiny = replace(DemoSettings.tiny(), arms=("drivecode",), closed_loop_episodes=1, closed_loop_steps=4)
    run_demo(tmp_path, tiny, progress=False)
    assert (tmp_path / "episodes.png").is_file()
    run_demo(tmp_path, replace(tiny, closed_loop_episodes=0), progress=False, overwrite=True)
    assert not (tmp_path / "episodes.png").exists() and (tmp_path / "trajectories.png").is_file()


def test_an_arm_run_removes_its_earlier_result_before_writing_weights(tmp_path, monkeypatch):
    # Before, a run interrupted after saving its weights (during its evaluation or closed loop) left the earlier
    # run's result beside them, which `--resume` reused: checkpoint/ then held a model results.json did not describe.
    import drivecode_hf.data as data
    from drivecode_hf.demo import DemoSettings, _run_arm

    (tmp_path / "arms").mkdir()
    earlier = tmp_path / "arms" / "drivecode.json"
    earlier.write_text('{"fingerprint": "old"}')

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(data, "load_driving_dataset", interrupted)
    with pytest.raises(KeyboardInterrupt):
        _run_arm("drivecode", str(tmp_path), DemoSettings.tiny())
    assert not earlier.exists()


def test_extra_dagger_rows_of_a_test_episode_are_refused_whatever_their_id(tmp_path):
    # A DAgger row names its episode by seed + episode (as the closed loop does), a generated row by
    # seed * 1_000_003 + episode: DAgger episode 1 of seed 1 is generated episode 2 of seed 0, the test episode
    # here, though the ids differ. Before, such rows were added (the check compared id strings).
    from drivecode_hf.data.dataset_io import finish_dataset_write, start_dataset_write
    from drivecode_hf.data.highway import generate_dataset
    from drivecode_hf.demo import _add_train_rows

    data = tmp_path / "data"
    samples = generate_dataset(
        data, n_episodes=3, steps_per_episode=3, scenarios=("highway",), progress=False
    )
    assert {s["id"].rsplit("-t", 1)[0] for s in samples if s["split"] == "test"} == {"highway-s0-e00002"}
    meta = json.loads((data / "meta.json").read_text())
    scene = tmp_path / "scene"
    row = {**samples[0], "id": "highway-s1-e00001-t0001-dagger", "origin": "dagger", "split": "train"}
    finish_dataset_write(start_dataset_write(scene), scene, [*samples, row], meta)
    with pytest.raises(ValueError, match="1 rows of episodes the demo tests on"):
        _add_train_rows(data, samples, scene)
    other = tmp_path / "other"  # env seed 1 + 2 = 3: no test episode
    row = {**row, "id": "highway-s1-e00002-t0001-dagger"}
    finish_dataset_write(start_dataset_write(other), other, [*samples, row], meta)
    assert len(_add_train_rows(data, samples, other)) == len(samples) + 1


def test_run_demo_checks_its_output_folder_itself(tmp_path):
    # The benchmarks call run_demo without the CLI's check: before, they wrote over a drive output's results.
    from drivecode_hf.demo import DemoSettings, run_demo

    (tmp_path / "results.json").write_text('{"policies": {}}')
    with pytest.raises(FileExistsError, match="already holds files this command did not write"):
        run_demo(tmp_path, DemoSettings.tiny(), progress=False)
    assert (tmp_path / "results.json").read_text() == '{"policies": {}}'


def test_the_closed_loop_table_shows_the_fallback_rate():
    # Before, an arm with no collision and no success had its cause (answers the controller could not use) only in
    # results.json.
    from drivecode_hf.demo import _closed_loop_markdown

    split = {
        "n_episodes": 4,
        "driving_score": 0.72,
        "route_completion": 1.0,
        "collision": 0.0,
        "success": 0.0,
    }
    table = "\n".join(
        _closed_loop_markdown({"drivecode": {"in_distribution": {**split, "fallback_rate": 0.58}}})
    )
    assert "| success | fallback |" in table and table.rstrip().endswith("| 0.00 | 0.58 |")
    older = "\n".join(
        _closed_loop_markdown({"drivecode": {"in_distribution": split}})
    )  # results.json without it
    assert older.rstrip().endswith("| 0.00 | n/a |")


def test_the_episode_plot_of_several_seeds_says_it_draws_seed_0(tmp_path, monkeypatch):
    # Before, with --train-seeds N the figure drew the arms of training seed 0 only and said nothing of it.
    import matplotlib.figure

    from drivecode_hf.demo import DemoSettings, _closed_loop_markdown, plot_closed_loop
    from drivecode_hf.driving.closed_loop import EpisodeSettings, drive_episodes
    from drivecode_hf.driving.policies import ConstantSpeedPolicy

    titles = []
    save = matplotlib.figure.Figure.savefig

    def record(fig, *args, **kwargs):
        titles.append(fig.get_suptitle())
        return save(fig, *args, **kwargs)

    monkeypatch.setattr(matplotlib.figure.Figure, "savefig", record)
    policy = ConstantSpeedPolicy()
    policy.name = "drivecode"
    episodes = drive_episodes([policy], ["highway"], 1, settings=EpisodeSettings(n_steps=2), progress=False)
    for e in episodes:
        e.train_seed = 0
    tiny = replace(DemoSettings.tiny(), arms=("drivecode",))
    assert plot_closed_loop(tmp_path / "one.png", episodes, tiny).is_file()
    assert plot_closed_loop(tmp_path / "two.png", episodes, replace(tiny, train_seeds=2)).is_file()
    assert titles[0] == "" and "training seed 0 (of 2)" in titles[1]
    closed = {"drivecode": {"in_distribution": {"n_episodes": 2, "driving_score": 0.5, "route_completion": 1.0,
                                                "collision": 0.0, "success": 0.0}}}  # fmt: skip
    assert "episodes.png draws the arms of training seed 0 only" in "\n".join(
        _closed_loop_markdown(closed, True)
    )
    assert "episodes.png" not in "\n".join(_closed_loop_markdown(closed, False))


def test_the_screens_failures_read_only_this_runs_seeds(tmp_path):
    # Before, `failures()` read every work/arms/*.json: an earlier call's further seeds passed for this run's.
    import importlib.util

    spec = importlib.util.spec_from_file_location(
        "screen_closed_loop", Path(__file__).parents[1] / "benchmarks" / "screen_closed_loop.py"
    )
    screen = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(screen)
    episode = {"success": False, "trajectory": [[0.0, 0.0], [1.0, 2.0]], "scenario": "highway", "seed": 30000,
               "end_reason": "collision", "driving_score": 0.25, "steps": 2, "fallbacks": 0}  # fmt: skip
    arms = tmp_path / "work" / "arms"
    arms.mkdir(parents=True)
    for name in ("drivecode", "drivecode-seed1", "drivecode-seed2"):
        (arms / f"{name}.json").write_text(json.dumps({"closed_loop_episodes": [episode]}))
    assert len(screen.failures(tmp_path)) == 3  # no results.json (a run that did not finish): every run
    (tmp_path / "results.json").write_text(
        json.dumps({"settings": {"arms": ["drivecode"], "train_seeds": 2}})
    )
    lines = screen.failures(tmp_path)
    assert [line.split()[0] for line in lines] == ["drivecode", "drivecode-seed1"]


def test_the_closed_loops_seed_interval_stays_in_the_driving_scores_range():
    # Before, `demo --tiny --train-seeds 2` gave the driving score a seed CI of [-0.95, 2.66].
    from dataclasses import MISSING, fields

    from drivecode_hf.demo import DemoSettings, _closed_loop_markdown, summarize_closed_loop
    from drivecode_hf.driving.closed_loop import EpisodeResult

    def episode(train_seed, score):
        blank = {
            f.name: 0 for f in fields(EpisodeResult) if f.default is MISSING and f.default_factory is MISSING
        }
        e = EpisodeResult(**{**blank, "policy": "drivecode", "scenario": "highway", "seed": 10_000,
                             "end_reason": "done", "driving_score": score, "steps": 4})  # fmt: skip
        e.train_seed = train_seed
        return e

    settings = replace(DemoSettings.tiny(), arms=("drivecode",), train_seeds=2, n_bootstrap=20)
    closed = summarize_closed_loop([episode(0, 0.1), episode(1, 0.9)], {"drivecode": [0, 1]}, settings)
    split = closed["drivecode"]["in_distribution"]
    assert split["driving_score"] == pytest.approx(0.5) and split["driving_score_seed_ci"] == [0.0, 1.0]
    assert "| [0.00, 1.00] |" in "\n".join(_closed_loop_markdown(closed))


def test_closed_loop_paired_subtracts_from_the_reference_arm_without_drivecode():
    # A run without a drivecode arm had compared its arms against drivecode: "drivecode_vs_text" and
    # "drivecode_vs_xval", each NaN on 0 pairs, and no comparison of the arms it had. Now the reference is the
    # first arm, as for the paired bootstrap and the checkpoint.
    from dataclasses import MISSING, fields

    from drivecode_hf.demo import DemoSettings, summarize_closed_loop
    from drivecode_hf.driving.closed_loop import EpisodeResult

    def episode(policy, seed, score):
        blank = {
            f.name: 0 for f in fields(EpisodeResult) if f.default is MISSING and f.default_factory is MISSING
        }
        e = EpisodeResult(**{**blank, "policy": policy, "scenario": "highway", "seed": seed,
                             "end_reason": "done", "driving_score": score, "steps": 4})  # fmt: skip
        e.train_seed = 0
        return e

    settings = replace(DemoSettings.tiny(), arms=("text", "xval"), n_bootstrap=20)
    episodes = [
        episode(p, k, score + 0.1 * k) for p, score in (("text", 0.2), ("xval", 0.5)) for k in range(3)
    ]
    paired = summarize_closed_loop(episodes, {"text": [0], "xval": [0]}, settings)["paired"]
    assert list(paired) == ["text_vs_xval"]
    assert paired["text_vs_xval"]["in_distribution"]["n"] == 3
    assert paired["text_vs_xval"]["in_distribution"]["diff"] == pytest.approx(-0.3)


def test_results_md_names_the_reference_arm_and_keeps_bleu_differences():
    # Arms without drivecode subtract from the first arm: the headers had said "drivecode minus other arm". BLEU-4
    # (0-1) with 2 decimals had shown the paper's Table II gap (26.69 vs 27.37, x100) as 0.27 and 0.27.
    from drivecode_hf.demo import results_markdown

    def arm(bleu):
        return {
            "n": 10,
            "speed_rmse": 1.0,
            "steer_rmse": 1.0,
            "waypoint_l2": 1.0,
            "bleu4": bleu,
            "cider": 2.2,
        }

    results = {
        "arms": {"text": arm(0.2669), "xval": arm(0.2737)},
        "data": {"n_train": 10, "n_test": 10, "n_eval": 10, "scenarios": ["highway"]},
        "parameters": 1000,
        "settings": {"train": {"max_steps": 1, "batch_size": 1}, "train_seeds": 2},
        "paired": {
            "text_vs_xval": {"speed": {"diff": -0.1, "ci": [-0.2, -0.05], "n": 10, "statistic": "rmse"}}
        },
        "paired_seeds": {
            "text_vs_xval": {"speed_rmse": {"diffs": [-0.1, -0.1], "mean": -0.1, "ci": [-0.2, 0.0]}}
        },
    }
    md = results_markdown(results)
    assert "## Paired bootstrap (text minus other arm; negative = text better;" in md
    assert "## Paired over training seeds (text minus other arm," in md and "drivecode" not in md
    assert "| BLEU-4 (x100) | CIDEr |" in md
    assert (
        "| text | n/a | n/a | n/a | 26.69 | 2.200 |" in md
        and "| xval | n/a | n/a | n/a | 27.37 | 2.200 |" in md
    )


def test_the_trajectory_plot_draws_every_arm_in_its_own_style():
    # variant and variant2 (and any arm beyond the three) had all been grey crosses in the plot and its legend.
    from drivecode_hf.demo import _arm_styles

    arms = ["drivecode", "text", "xval", "variant", "variant2", "a", "b", "c", "d", "e"]
    styles = _arm_styles(arms)
    assert list(styles) == arms and len(set(styles.values())) == len(arms)


def _one_seed_results(arms: dict, n_test: int) -> dict:
    """A one-seed results.json with only `arms` filled in, for `results_markdown`."""
    return {
        "arms": arms,
        "data": {"n_train": 10, "n_test": n_test, "n_eval": n_test, "scenarios": ["highway"]},
        "parameters": 1000,
        "settings": {"train": {"max_steps": 1, "batch_size": 1}, "train_seeds": 1},
        "paired": {},
    }


def test_results_md_says_when_the_normalised_l2_is_over_other_sample_counts():
    # ||e||_2 / N of an arm that parsed half the samples is sqrt(2) larger for the same errors; nothing had said so.
    from drivecode_hf.demo import results_markdown

    def arm(parsed):
        return {"n": 100, "speed_norm_l2": 0.1, "field_evaluated": {"speed": parsed, "waypoints": parsed}}

    results = _one_seed_results({"drivecode": arm(100), "text": arm(50)}, n_test=100)
    note = "‖e‖₂/N is over each arm's parsed samples (N for speed / waypoints: drivecode 100 / 100, text 50 / 50)"
    assert note in results_markdown(results)
    results["arms"]["text"] = arm(100)
    assert "‖e‖₂/N is over" not in results_markdown(results)


def test_results_md_says_when_the_control_rmses_are_over_other_sample_counts():
    # The demo's drivecode arm did not parse the steering of a 25-degree lane change that text and xVal answered
    # 26 and 34 degrees off: its steer RMSE 3.23 stood below text's 3.45 and xVal's 3.47 with nothing saying so (on
    # the 333 samples all three parsed: 3.23, 3.14, 2.93).
    from drivecode_hf.demo import results_markdown

    def arm(steer):
        return {
            "n": 335,
            "steer_rmse": 3.0,
            "field_evaluated": {"speed": 335, "steer": steer, "waypoints": 335},
        }

    results = _one_seed_results({"drivecode": arm(333), "text": arm(335)}, n_test=335)
    note = "RMSE and A_δ are over each arm's parsed samples (N for speed / steer: drivecode 335 / 333, text 335 / 335)"
    md = results_markdown(results)
    assert note in md and md.index(note) < md.index("## Trajectory")
    results["arms"]["drivecode"] = arm(335)
    assert "RMSE and A_δ are over" not in results_markdown(results)


def test_results_md_says_when_a_headline_is_over_fewer_seeds_than_were_trained():
    # Three seeds, speed parsed in one: results.md had shown that seed's RMSE with its bootstrap CI over test
    # samples, under "Brackets: 95 % t-interval over 3 training seeds (values are means over seeds)".
    import numpy as np

    from drivecode_hf.demo import results_markdown
    from drivecode_hf.evaluation.comparison import aggregate_seeds

    rng = np.random.default_rng(0)
    per_seed, errors = [], []
    for k in range(3):
        e = {"speed": np.abs(rng.normal(0, 1, 40)), "steer": np.abs(rng.normal(0, 2, 40)),
             "waypoint": np.abs(rng.normal(1, 0.3, 40))}  # fmt: skip
        if k:
            e["speed"][:] = np.nan  # seeds 1 and 2 parsed no speed
        if k == 2:
            e["waypoint"][:] = np.nan  # seed 2 no waypoints either
        per_seed.append(
            {
                "n": 40,
                "parse_failures": 40 * (k > 0),
                "speed_rmse": float(np.sqrt(np.mean(e["speed"] ** 2))),
                "steer_rmse": float(np.sqrt(np.mean(e["steer"] ** 2))),
                "waypoint_l2": float(np.mean(e["waypoint"])),
                "heading_error": 1.0 + k,
            }  # fmt: skip
        )
        errors.append(e)
    pooled = {name: np.stack([e[name] for e in errors]) for name in ("speed", "steer", "waypoint")}
    arm = aggregate_seeds(per_seed, pooled, 50, 0)
    results = {
        "arms": {"drivecode": arm},
        "data": {"n_train": 10, "n_test": 40, "n_eval": 40, "scenarios": ["highway"]},
        "parameters": 1000,
        "settings": {"train": {"max_steps": 1, "batch_size": 1}, "train_seeds": 3},
        "paired": {},
    }
    rows = [line for line in results_markdown(results).splitlines() if line.startswith("| drivecode |")]
    speed = f"{per_seed[0]['speed_rmse']:.3f} (1 of 3 seeds)"  # one seed: no interval (none over seeds)
    assert rows[0].startswith(f"| drivecode | {speed} |"), rows[0]
    low, high = arm["steer_rmse_seed_ci"]
    assert f"| {arm['steer_rmse']:.3f} [{low:.3f}, {high:.3f}] |" in rows[0]  # every seed: as before
    low, high = arm["waypoint_l2_seed_ci"]
    assert rows[1].startswith(
        f"| drivecode | {arm['waypoint_l2']:.3f} [{low:.3f}, {high:.3f}] (2 of 3 seeds) |"
    )
    low, high = arm["heading_error_seed_ci"]
    assert f"| 2.000 [{low:.3f}, {high:.3f}] |" in rows[1]


def test_results_md_by_origin_says_when_a_cell_is_over_fewer_seeds():
    # Seed 1 parsed no speed in the "lead" group: its cell had shown seed 0's RMSE alone as the mean over seeds.
    import numpy as np

    from drivecode_hf.demo import _by_origin_markdown
    from drivecode_hf.evaluation.comparison import errors_by_group

    groups = ["expert", "lead", "expert", "lead"]
    seed0 = {"speed": np.array([1.0, 2.0, 3.0, 4.0]), "steer": np.ones(4), "waypoint": np.ones(4)}
    seed1 = {"speed": np.array([2.0, np.nan, 2.0, np.nan]), "steer": np.ones(4), "waypoint": np.ones(4)}
    several = errors_by_group([seed0, seed1], groups)
    assert several["lead"]["speed_rmse_seeds"][0] == pytest.approx(np.sqrt(10.0))
    assert np.isnan(several["lead"]["speed_rmse_seeds"][1])
    rows = [line for line in _by_origin_markdown({"drivecode": several}) if line.startswith("| drivecode |")]
    assert rows[0] == f"| drivecode | expert | 2 | {(np.sqrt(5) + 2) / 2:.3f} | 1.000 | 1.000 |"  # every seed
    assert rows[1] == f"| drivecode | lead | 2 | {np.sqrt(10):.3f} (1 of 2 seeds) | 1.000 | 1.000 |"
    one = errors_by_group([seed1], groups)  # one seed: no per-seed values, no count, as before
    assert one["lead"] == {"n": 2, "speed_rmse": pytest.approx(np.nan, nan_ok=True), "steer_rmse": 1.0,
                           "waypoint_l2": 1.0}  # fmt: skip
    assert "| drivecode | lead | 2 | n/a | 1.000 | 1.000 |" in _by_origin_markdown({"drivecode": one}, False)


def test_the_checkpoints_card_is_the_saved_arms(tmp_path):
    # The checkpoint is the reference arm, `drivecode` or, in a run without it (`DemoSettings(arms=...)`), the first;
    # its card always said `drivecode`, with that arm's (absent) figures: no metrics, another arm's number path.
    from _helpers_model import TINY_TEXT_CONFIGS
    from _helpers_processor import driving_tokenizer
    from huggingface_hub import ModelCard

    from drivecode_hf import DriveCodeConfig, DriveCodeForCausalLM, DriveCodeProcessor
    from drivecode_hf.demo import _write_checkpoint

    processor = DriveCodeProcessor(tokenizer=driving_tokenizer(), number_mode="text")
    text_config = dict(TINY_TEXT_CONFIGS["llama"], vocab_size=len(processor.tokenizer))
    config = DriveCodeConfig(
        text_config=text_config, number_token_id=processor.number_token_id, number_mode="text"
    )
    DriveCodeForCausalLM(config).save_pretrained(tmp_path / "text")
    processor.save_pretrained(tmp_path / "text")
    figures = {"speed_rmse": 1.5, "steer_rmse": 2.5, "waypoint_l2": 3.5, "parse_failures": 0}
    results = {
        "arms": {"text": figures, "xval": {**figures, "speed_rmse": 9.0}},
        "settings": {"train": {"learning_rate": 1e-3, "warmup_ratio": 0.03, "max_steps": 10, "batch_size": 2,
                               "seed": 0}, "size": {"hidden_size": 32, "num_hidden_layers": 2}},
        "data": {"n_eval": 4, "n_train": 10, "scenarios": ["highway"]},
        "parameters": 123,
    }  # fmt: skip
    _write_checkpoint(tmp_path / "text", tmp_path / "checkpoint", results)
    card = ModelCard.load(tmp_path / "checkpoint" / "README.md")
    assert card.data.model_name == "drivecode-highway-text" and "* Arm: `text`" in card.text
    assert [r.metric_value for r in card.data.eval_results] == [1.5, 2.5, 3.5]
