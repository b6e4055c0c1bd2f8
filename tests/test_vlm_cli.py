"""`drivecode train --base FOLDER --lora R` on a pretrained LLaVA-NeXT folder (and a plain causal-LM folder), then
`drivecode eval --device --dtype` on the merged result."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from _helpers_data import speed_sample, write_speed_dataset
from _helpers_processor import driving_tokenizer
from _helpers_vlm import random_image, tiny_llava_next_folder
from huggingface_hub import ModelCard
from transformers import AutoConfig, LlamaConfig, LlamaForCausalLM

from drivecode_hf.cli import main
from drivecode_hf.data.dataset_io import finish_dataset_write, start_dataset_write
from drivecode_hf.pretrained_base import base_kind, load_checkpoint, parse_dtype

pytest.importorskip("peft")


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory) -> Path:
    return write_speed_dataset(tmp_path_factory.mktemp("vlm_cli") / "data", n_train=8, n_test=2)


@pytest.fixture(scope="module")
def image_data_dir(tmp_path_factory) -> Path:
    """Like `drivecode data --render`: a frame per sample, prompts starting with `<image>`."""
    from PIL import Image

    out = tmp_path_factory.mktemp("vlm_cli_images") / "data"
    staging = start_dataset_write(out)
    (staging / "images").mkdir()
    samples = []
    for i in range(6):
        sample = speed_sample(i, "train" if i < 4 else "test")
        sample["conversations"][0]["value"] = "<image>\n" + sample["conversations"][0]["value"]
        Image.fromarray(random_image(20, 30, i)).save(staging / "images" / f"{i}.png")
        sample["images"] = [f"images/{i}.png"]
        samples.append(sample)
    meta = {
        "generator": "drivecode_hf.data.highway.generate_dataset",
        "settings": {},
        "counts": {"train": 4, "test": 2},
    }
    finish_dataset_write(staging, out, samples, meta)
    return out


def _backend_state(folder) -> tuple:
    saved = json.loads((Path(folder) / "tokenizer.json").read_text())
    return saved["padding"], saved["truncation"]


def _train_and_eval(base: str, data_dir: Path, out: Path, capsys, eval_steps: str = "0") -> dict:
    argv = ["train", "--data", str(data_dir), "--output", str(out), "--base", base, "--lora", "2",
            "--max-steps", "2", "--batch-size", "4", "--eval-steps", eval_steps, "--save-steps", "0",
            "--eval-samples", "2"]  # fmt: skip
    assert main(argv) == 0
    assert "trainable params" in capsys.readouterr().out
    assert (out / "lora_adapter" / "adapter_model.safetensors").is_file()
    assert (out / "lora_adapter" / "processor_config.json").is_file()
    # The tokenizer.json padding / truncation are the base's, with an evaluation or without (before: an evaluation's
    # left padding for generation stayed on the backend tokenizer and was saved).
    for folder in (out, out / "lora_adapter"):
        assert _backend_state(folder) == _backend_state(base), folder
    metrics_file = out / "metrics.json"
    argv = ["eval", "--checkpoint", str(out), "--data", str(data_dir), "--max-samples", "2",
            "--max-new-tokens", "6", "--device", "cpu", "--dtype", "float32", "--output", str(metrics_file)]  # fmt: skip
    assert main(argv) == 0
    return json.loads(metrics_file.read_text())


def test_train_base_llava_next_folder_with_lora_then_eval(data_dir, tmp_path, capsys):
    metrics = _train_and_eval(tiny_llava_next_folder(), data_dir, tmp_path / "run", capsys)
    assert metrics["n"] == 2
    config = json.loads((tmp_path / "run" / "config.json").read_text())
    assert config["model_type"] == "drivecode_vlm" and config["vlm_config"]["model_type"] == "llava_next"
    model, processor = load_checkpoint(tmp_path / "run", "cpu", "bfloat16")
    assert (
        model.language_model.dtype == torch.bfloat16
        and model.number_head.linear_1.weight.dtype == torch.float32
    )
    assert type(processor).__name__ == "DriveCodeVLMProcessor"
    # The card names the local base (before: "base: none (trained from scratch)", "a decoder LM", text-generation).
    card = ModelCard.load(tmp_path / "run" / "README.md")
    assert card.data.pipeline_tag == "image-text-to-text" and card.data.base_model is None
    folder = Path(tiny_llava_next_folder()).name
    assert f"base: a local `LlavaNextForConditionalGeneration` checkpoint (folder `{folder}`;" in card.text
    assert "a vision-language model (its vision tower, projector and LM)" in card.text
    assert "trained from scratch" not in card.text
    assert (
        f"--base {folder} --lora 2`" in card.text
        and str(Path(tiny_llava_next_folder()).parent) not in card.text
    )  # no path
    # Trained on image-less data (`load_driving_dataset` gives each row an empty `images` list): the text features
    # and a record of text prompts, which `drivecode drive` gives it without a word (before: the VLM collator,
    # `prompt_frames` "other", and a warning that it was trained on frames of other data, its text prompts perhaps
    # never seen).
    import warnings

    from drivecode_hf.cli import TRAIN_RECORD
    from drivecode_hf.driving.policies import load_model_policy

    assert json.loads((tmp_path / "run" / TRAIN_RECORD).read_text())["prompt_frames"] is None
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        assert load_model_policy(tmp_path / "run").frames is False


def test_train_base_llava_next_on_rendered_frames_keeps_the_images(
    image_data_dir, tmp_path, capsys, monkeypatch
):
    from drivecode_hf.models.drivecode.modeling_vlm_drivecode import DriveCodeVLMForConditionalGeneration

    seen = []
    original = DriveCodeVLMForConditionalGeneration.embed_images

    def counting(self, input_ids, inputs_embeds, pixel_values, image_sizes):
        seen.append(tuple(pixel_values.shape))
        return original(self, input_ids, inputs_embeds, pixel_values, image_sizes)

    monkeypatch.setattr(DriveCodeVLMForConditionalGeneration, "embed_images", counting)
    metrics = _train_and_eval(
        tiny_llava_next_folder(), image_data_dir, tmp_path / "run", capsys, eval_steps="2"
    )
    assert metrics["n"] == 2
    # 2 train steps of the 4 framed samples (and one eval pass): every batch carried its frames into the VLM.
    assert len(seen) >= 3 and all(shape[0] in (2, 4) for shape in seen), seen
    log = json.loads((tmp_path / "run" / "drivecode_train.json").read_text())
    assert any("eval_loss" in entry for entry in log["log_history"])
    # The card's example gives the model a frame, as it was trained (before: the generic text-only highway prompt,
    # the row's `<image>` prompt refused), and runs as written in a Python without drivecode_hf.
    from _helpers_card import card_example_prompt, card_snippet
    from _helpers_subprocess import run_without_drivecode
    from PIL import Image

    from drivecode_hf.data import load_driving_dataset

    card = ModelCard.load(tmp_path / "run" / "README.md")
    first_test_prompt = load_driving_dataset(image_data_dir)["test"][0]["conversations"][0]["value"]
    assert card_example_prompt(card.text) == first_test_prompt and first_test_prompt.startswith("<image>\n")
    snippet = card_snippet(card.text).replace("PATH_OR_REPO", str(tmp_path / "run"))
    assert '"images": images' in snippet
    Image.fromarray(random_image(20, 30, 0)).save(tmp_path / "frame.png")
    out = run_without_drivecode(snippet.replace('"frame.png"', repr(str(tmp_path / "frame.png"))))
    assert out.stdout.strip(), out


def test_train_base_llava_next_saves_the_bases_tokenizer_json_padding_with_an_evaluation_or_without(
    data_dir, tmp_path
):
    """The evaluation's left-padded generation call left left padding on the backend `tokenizers.Tokenizer`, and
    the final save wrote it into tokenizer.json (`"padding": {"strategy": "BatchLongest", "direction": "Left"}`),
    met by `tokenizers.Tokenizer.from_file` users and by a reload's `padding_side`; without an evaluation: null."""
    for eval_steps in ("2", "0"):
        out = tmp_path / f"eval-{eval_steps}"
        argv = ["train", "--data", str(data_dir), "--output", str(out), "--base", tiny_llava_next_folder(),
                "--lora", "2", "--max-steps", "2", "--batch-size", "4", "--eval-steps", eval_steps,
                "--save-steps", "0", "--eval-samples", "2"]  # fmt: skip
        assert main(argv) == 0
        for folder in (out, out / "lora_adapter"):
            assert _backend_state(folder) == _backend_state(tiny_llava_next_folder()), folder


def test_train_base_causal_lm_folder_with_lora_then_eval(data_dir, tmp_path, capsys):
    tokenizer = driving_tokenizer()
    config = LlamaConfig(vocab_size=len(tokenizer), hidden_size=32, intermediate_size=64, num_hidden_layers=1,
                         num_attention_heads=2, pad_token_id=tokenizer.pad_token_id)  # fmt: skip
    LlamaForCausalLM(config).save_pretrained(tmp_path / "llama")
    tokenizer.save_pretrained(tmp_path / "llama")
    metrics = _train_and_eval(str(tmp_path / "llama"), data_dir, tmp_path / "run", capsys)
    assert metrics["n"] == 2
    assert AutoConfig.from_pretrained(tmp_path / "run").model_type == "drivecode"
    card = ModelCard.load(tmp_path / "run" / "README.md")
    assert card.data.pipeline_tag == "text-generation"
    assert (
        "base: a local `LlamaForCausalLM` checkpoint (folder `llama`;" in card.text
        and "a decoder LM" in card.text
    )
    # It says the weights are a LoRA fine-tune's, merged (before: "`drivecode train --arm drivecode --base llama`:
    # AdamW, ...", as for a full fine-tune), and the adapters' own card (PEFT's) declares no `base_model`: it was
    # `''`, which the Hub refuses, with the tag `base_model:adapter:`.
    assert "--base llama --lora 2`: LoRA adapters of rank 2 (PEFT), merged into these weights" in card.text
    adapter_card = ModelCard.load(tmp_path / "run" / "lora_adapter" / "README.md").data
    assert "base_model" not in adapter_card.to_dict() and "base_model:adapter:" not in adapter_card.tags
    # Trained again into the same folder without --lora: the earlier run's adapters go (they stayed, beside the
    # new model, and an upload would have published them).
    argv = ["train", "--data", str(data_dir), "--output", str(tmp_path / "run"), "--base", str(tmp_path / "llama"),
            "--max-steps", "1", "--batch-size", "4", "--eval-steps", "0", "--save-steps", "0", "--overwrite"]  # fmt: skip
    assert main(argv) == 0
    assert (
        not (tmp_path / "run" / "lora_adapter").exists()
        and (tmp_path / "run" / "model.safetensors").is_file()
    )


def test_base_kind_and_dtype_errors(tmp_path):
    assert base_kind(tiny_llava_next_folder()) == "vlm"
    with pytest.raises(ValueError, match="not a model folder"):
        base_kind(tmp_path / "missing")
    AutoConfig.for_model("qwen2_vl").save_pretrained(tmp_path / "qwen")
    with pytest.raises(ValueError, match=r"'qwen2_vl' is not supported \(multimodal RoPE"):
        base_kind(tmp_path / "qwen")
    assert parse_dtype("bf16") is torch.bfloat16 and parse_dtype("auto") is None
    with pytest.raises(ValueError, match="--dtype 'int8'"):
        parse_dtype("int8")


@pytest.mark.slow
def test_two_process_ddp_lora_on_llava_next_stays_in_sync(tmp_path):
    """`torchrun` x 2 (gloo, CPU) of `drivecode train --base <LLaVA-NeXT> --lora 2`: replicas end bit-identical."""
    import os
    import socket
    import subprocess
    import sys

    pytest.importorskip("highway_env")
    from drivecode_hf.data import generate_dataset

    generate_dataset(
        tmp_path / "data", n_episodes=2, steps_per_episode=10, seed=3, test_fraction=0.5, progress=False
    )
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    cmd = [
        sys.executable, "-m", "torch.distributed.run", "--nproc_per_node=2", f"--master_port={port}",
        "--master_addr=127.0.0.1", "--no-python", sys.executable, "-m", "drivecode_hf.cli", "train",
        "--data", str(tmp_path / "data"), "--output", str(tmp_path / "run"), "--max-steps", "3", "--batch-size", "2",
        "--base", tiny_llava_next_folder(), "--lora", "2", "--eval-steps", "0", "--write-param-digest",
    ]  # fmt: skip
    env = dict(os.environ, OMP_NUM_THREADS="1", HF_HUB_OFFLINE="1", HF_DATASETS_OFFLINE="1")
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=400)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    reports = [
        dict(kv.split("=") for kv in (tmp_path / "run" / f"param_digest_rank{r}.txt").read_text().split())
        for r in (0, 1)
    ]
    assert reports[0]["initial"] == reports[1]["initial"]  # the number path seeded alike on both ranks
    assert reports[0]["final"] == reports[1]["final"] != reports[0]["initial"]


@pytest.mark.parametrize("base, lora", [("llama", "2"), ("llava_next", "2"), ("llava_next", None)])
def test_resume_of_a_run_killed_in_its_final_save_saves_its_last_checkpoint(base, lora, data_dir, tmp_path):
    # As tests/test_cli.py's full-model run, on a pretrained base, with --lora (the checkpoints hold the adapters)
    # and without: 2 steps an epoch, the last checkpoint (step 3) inside one. Before, --resume trained a step 4.
    import shutil

    from _helpers_runs import as_killed, comparable_record, folder_files, saved_files

    if base == "llama":
        tokenizer = driving_tokenizer()
        config = LlamaConfig(vocab_size=len(tokenizer), hidden_size=32, intermediate_size=64, num_hidden_layers=1,
                             num_attention_heads=2, pad_token_id=tokenizer.pad_token_id)  # fmt: skip
        LlamaForCausalLM(config).save_pretrained(tmp_path / "llama")
        tokenizer.save_pretrained(tmp_path / "llama")
        base = str(tmp_path / "llama")
    else:
        base = tiny_llava_next_folder()
    unkilled, run = tmp_path / "unkilled", tmp_path / "run"
    argv = ["train", "--data", str(data_dir), "--output", str(unkilled), "--base", base, "--max-steps", "3",
            "--batch-size", "4", "--eval-steps", "3", "--eval-samples", "1", "--save-steps", "3",
            *(["--lora", lora] if lora else [])]  # fmt: skip
    assert main(argv) == 0
    shutil.copytree(unkilled, run)
    checkpoints = folder_files(as_killed(run, after=3) / "trainer")
    assert main(["train", "--data", str(data_dir), "--output", str(run), "--resume"]) == 0
    assert folder_files(run / "trainer") == checkpoints
    assert saved_files(run) == saved_files(
        unkilled
    )  # the merged model (and adapters) bit for bit, card, code
    assert (run / "lora_adapter").is_dir() == bool(lora)
    assert comparable_record(run) == comparable_record(unkilled)


def test_resume_of_a_llava_next_run_goes_on_from_its_checkpoints_weights(data_dir, tmp_path):
    # Before, the Trainer loaded the checkpoint's file as it is into the model's modules (strict=False): a LLaVA-NeXT
    # is saved under other key names (`language_model.model.*` for `model.language_model.*`), so none of its weights
    # loaded (only a warning listed them as missing) and the resumed run went on from the base model's weights.
    import shutil

    from _helpers_runs import as_killed, comparable_record, saved_files

    unkilled, run = tmp_path / "unkilled", tmp_path / "run"
    argv = ["train", "--data", str(data_dir), "--output", str(unkilled), "--base", tiny_llava_next_folder(),
            "--max-steps", "4", "--batch-size", "4", "--eval-steps", "0", "--save-steps", "2"]  # fmt: skip
    assert main(argv) == 0
    shutil.copytree(unkilled, run)
    as_killed(run, after=2)
    assert main(["train", "--data", str(data_dir), "--output", str(run), "--resume"]) == 0
    ours, theirs = saved_files(run), saved_files(unkilled)
    for files in (ours, theirs):  # (the TrainingArguments pickled in checkpoint-4 hold the output's path)
        files.pop("trainer/checkpoint-4/training_args.bin")
    assert ours == theirs  # the model bit for bit, checkpoint-4's optimiser state too
    assert comparable_record(run) == comparable_record(unkilled)  # (the losses logged after step 2 too)
