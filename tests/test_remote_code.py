"""A saved folder loads through AutoModel / AutoModelForCausalLM in a process where drivecode_hf is absent."""

from __future__ import annotations

import json

import pytest
import torch
from _helpers_model import number_batch, tiny_model
from _helpers_subprocess import assert_same_outputs, run_without_drivecode
from safetensors.torch import load_file

REMOTE_FILES = {"configuration_drivecode.py", "modeling_drivecode.py"}


@pytest.fixture(params=["llama", "gpt2"])
def saved(request, tmp_path):
    model = tiny_model(request.param, text_overrides={"tie_word_embeddings": True})
    model.save_pretrained(tmp_path)
    ids, values = number_batch()
    torch.save({"input_ids": ids, "number_values": values}, tmp_path / "probe_inputs.pt")
    with torch.no_grad():
        out = model(input_ids=ids, number_values=values)
    return tmp_path, out


def test_folder_holds_safetensors_auto_map_and_remote_code(saved):
    folder, _ = saved
    files = {p.name for p in folder.iterdir()}
    assert REMOTE_FILES <= files and "model.safetensors" in files
    assert not any(name.endswith((".bin", ".pt")) and name != "probe_inputs.pt" for name in files)
    auto_map = json.loads((folder / "config.json").read_text())["auto_map"]
    assert auto_map == {
        "AutoConfig": "configuration_drivecode.DriveCodeConfig",
        "AutoModel": "modeling_drivecode.DriveCodeForCausalLM",
        "AutoModelForCausalLM": "modeling_drivecode.DriveCodeForCausalLM",
    }
    # The remote-code set must not import the package itself (it is absent where the folder is used).
    for name in REMOTE_FILES:
        assert "drivecode_hf" not in (folder / name).read_text().replace("`drivecode_hf`", "")


def test_fresh_process_remote_code_load_gives_identical_outputs(saved):
    """Both Auto classes, in one child process (a fresh interpreter costs seconds)."""
    folder, expected = saved
    code = f"""
        import torch, transformers
        probe = torch.load({str(folder / "probe_inputs.pt")!r})  # our own tensors, written by the test
        results = {{}}
        for auto_class in (transformers.AutoModelForCausalLM, transformers.AutoModel):
            model = auto_class.from_pretrained({str(folder)!r}, trust_remote_code=True).eval()
            assert type(model).__module__.startswith("transformers_modules"), type(model).__module__
            with torch.no_grad():
                out = model(input_ids=probe["input_ids"], number_values=probe["number_values"])
            results[auto_class.__name__] = {{"logits": out.logits, "number_predictions": out.number_predictions}}
            print("loaded", auto_class.__name__, type(model).__name__)
        torch.save(results, {str(folder / "out.pt")!r})
    """
    proc = run_without_drivecode(code)
    assert "loaded AutoModelForCausalLM DriveCodeForCausalLM" in proc.stdout
    assert "loaded AutoModel DriveCodeForCausalLM" in proc.stdout
    for got in torch.load(folder / "out.pt").values():
        assert_same_outputs(got["logits"], expected.logits, "logits")
        assert_same_outputs(got["number_predictions"], expected.number_predictions, "number_predictions")


def test_tied_head_round_trip(tmp_path):
    from drivecode_hf import DriveCodeForCausalLM

    model = tiny_model("llama", text_overrides={"tie_word_embeddings": True})
    lm = model.language_model
    assert lm.lm_head.weight.data_ptr() == lm.model.embed_tokens.weight.data_ptr()
    with torch.no_grad():  # make the shared matrix distinctive, so a head re-initialised on load would show
        lm.model.embed_tokens.weight.mul_(3.0)
    model.save_pretrained(tmp_path)
    stored = load_file(tmp_path / "model.safetensors")
    assert "language_model.model.embed_tokens.weight" in stored
    again = DriveCodeForCausalLM.from_pretrained(tmp_path)
    lm2 = again.language_model
    assert lm2.lm_head.weight.data_ptr() == lm2.model.embed_tokens.weight.data_ptr()
    ids, values = number_batch()
    torch.testing.assert_close(again(input_ids=ids, number_values=values).logits,
                               model(input_ids=ids, number_values=values).logits, rtol=0, atol=0)  # fmt: skip


def test_untied_head_round_trip(tmp_path):
    from drivecode_hf import DriveCodeForCausalLM

    model = tiny_model("qwen2", text_overrides={"tie_word_embeddings": False})
    lm = model.language_model
    assert lm.lm_head.weight.data_ptr() != lm.model.embed_tokens.weight.data_ptr()
    model.save_pretrained(tmp_path)
    assert "language_model.lm_head.weight" in load_file(tmp_path / "model.safetensors")
    again = DriveCodeForCausalLM.from_pretrained(tmp_path)
    torch.testing.assert_close(again.language_model.lm_head.weight, lm.lm_head.weight, rtol=0, atol=0)


def test_plain_lm_checkpoint_loads_into_language_model(tmp_path):
    """A bare checkpoint of the wrapped LM (no number path) loads into `language_model.*`."""
    from drivecode_hf import DriveCodeForCausalLM

    model = tiny_model("llama")
    model.language_model.save_pretrained(tmp_path / "lm")
    loaded = DriveCodeForCausalLM.from_pretrained(tmp_path / "lm", config=model.config)
    torch.testing.assert_close(loaded.language_model.model.embed_tokens.weight,
                               model.language_model.model.embed_tokens.weight)  # fmt: skip


@pytest.mark.parametrize(
    "first, second", [({}, {"max_shard_size": "50KB"}), ({"max_shard_size": "50KB"}, {})]
)
def test_a_save_over_an_earlier_one_of_the_other_layout_loads_as_saved(tmp_path, first, second):
    """Sharded over single-file and back: the earlier save's weights file goes. transformers 5.27.1 removes an earlier
    save's shards only, so a sharded save left model.safetensors beside its shards and from_pretrained loaded that
    file (the earlier weights, silently); a single-file save left an index naming removed shards."""
    from drivecode_hf import DriveCodeForCausalLM

    earlier, model = tiny_model("llama", seed=0), tiny_model("llama", seed=1)
    earlier.save_pretrained(tmp_path, **first)
    model.save_pretrained(tmp_path, **second)
    names = {p.name for p in tmp_path.iterdir() if "safetensors" in p.name}
    if second:  # sharded: every number-path weight in the index
        index = json.loads((tmp_path / "model.safetensors.index.json").read_text())["weight_map"]
        assert names == {"model.safetensors.index.json", *index.values()} and len(set(index.values())) > 1
        assert {k for k in index if k.startswith("number_")} == {
            k for k in model.state_dict() if k.startswith("number_")
        }
    else:
        assert names == {"model.safetensors"}
    loaded = DriveCodeForCausalLM.from_pretrained(tmp_path)
    for key, value in model.state_dict().items():
        torch.testing.assert_close(loaded.state_dict()[key], value, rtol=0, atol=0, msg=key)


def test_the_top_level_tie_flag_follows_the_wrapped_lm_through_load_overrides(tmp_path):
    """`tie_word_embeddings` is the wrapped LM's: before, `from_pretrained(folder, tie_word_embeddings=False)` left
    the head tied and the config saying untied (as PEFT reads it), and `text_config={"tie_word_embeddings": False}`
    untied the head with the top level still saying tied."""
    from drivecode_hf import DriveCodeForCausalLM

    tiny_model("llama", text_overrides={"tie_word_embeddings": True}).save_pretrained(tmp_path)
    with pytest.raises(ValueError, match=r"tie_word_embeddings=False is not an input.*text_config=\{"):
        DriveCodeForCausalLM.from_pretrained(tmp_path, tie_word_embeddings=False)
    assert DriveCodeForCausalLM.from_pretrained(tmp_path, tie_word_embeddings=True).config.tie_word_embeddings
    untied = DriveCodeForCausalLM.from_pretrained(tmp_path, text_config={"tie_word_embeddings": False})
    embeddings, head = untied.get_input_embeddings().weight, untied.get_output_embeddings().weight
    assert embeddings.data_ptr() != head.data_ptr() and untied.config.tie_word_embeddings is False
