"""LoRA through PEFT (`drivecode_hf.lora`) on a wrapped LLaVA-NeXT and on a text-only DriveCode model: what is
trained, a short CPU fine-tune whose loss goes down, adapters saved with the processor, reload and merge."""

from __future__ import annotations

import pytest
import torch
from _helpers_model import number_batch, tiny_model
from _helpers_vlm import driving_conversation, random_image, tiny_idefics3, tiny_llava_next

from drivecode_hf import (
    DriveCodeVLMForConditionalGeneration,
    DriveCodeVLMProcessor,
    save_drivecode_folder,
    wrap_pretrained_vlm,
)
from drivecode_hf.lora import apply_lora, load_lora, lora_config, new_token_ids, save_lora

pytest.importorskip("peft")  # the `lora` extra (part of `test`)


def _batch(processor):
    return processor(
        text=[driving_conversation(), driving_conversation("4", "5.5")],
        images=[random_image(20, 30, 0), random_image(32, 16, 1)],
    )


def _fine_tune(model, batch, steps: int = 12, lr: float = 1e-2) -> list[float]:
    optimizer = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=lr)
    model.train()
    losses = []
    for _ in range(steps):
        loss = model(**batch).loss
        loss.backward()
        optimizer.step()
        optimizer.zero_grad()
        losses.append(loss.item())
    model.eval()
    return losses


def test_lora_on_llava_next_trains_adapters_number_path_and_new_tokens_only(capsys):
    model, processor = wrap_pretrained_vlm(*tiny_llava_next())
    peft_model = apply_lora(model, r=4)
    assert "trainable params" in capsys.readouterr().out
    trainable = [name for name, p in peft_model.named_parameters() if p.requires_grad]
    assert trainable and all(
        "lora_" in n or "modules_to_save" in n or "trainable_tokens_delta" in n for n in trainable
    )
    assert not any("vision_tower" in n or "multi_modal_projector" in n for n in trainable)
    assert any("number_projector.modules_to_save" in n for n in trainable)
    assert any("number_head.modules_to_save" in n for n in trainable)
    assert any("embed_tokens.token_adapter" in n for n in trainable)
    assert any("lm_head.token_adapter" in n for n in trainable)  # the tiny Llama's head is untied
    # PEFT keeps a frozen original beside each trained copy of the number path: counted once in the share.
    from drivecode_hf.lora import trainable_share

    trained, total, _ = trainable_share(peft_model)
    kept = [p for n, p in peft_model.named_parameters() if "original_module" not in n]
    assert total == sum(p.numel() for p in kept) < sum(p.numel() for p in peft_model.parameters())
    assert trained == sum(p.numel() for p in kept if p.requires_grad)


@pytest.mark.parametrize("build", [tiny_llava_next, tiny_idefics3], ids=["llava_next", "idefics3"])
def test_lora_fine_tune_save_reload_merge_equal(tmp_path, build):
    torch.manual_seed(0)
    model, processor = wrap_pretrained_vlm(*build())
    model.save_pretrained(tmp_path / "base")
    peft_model = apply_lora(model, r=4, verbose=False)
    batch = _batch(processor)
    losses = _fine_tune(peft_model, batch)
    assert losses[-1] < 0.9 * losses[0], losses
    with torch.no_grad():
        expected = peft_model(**batch)
    save_lora(peft_model, processor, tmp_path / "adapter")
    assert (tmp_path / "adapter" / "adapter_model.safetensors").is_file()
    from huggingface_hub import ModelCard

    # (PEFT's card said text-generation for a VLM's adapters)
    assert ModelCard.load(tmp_path / "adapter" / "README.md").data.pipeline_tag == "image-text-to-text"
    processor_again = DriveCodeVLMProcessor.from_pretrained(tmp_path / "adapter")
    assert torch.equal(
        processor_again(**_text_and_images())["input_ids"], processor(**_text_and_images())["input_ids"]
    )

    base = DriveCodeVLMForConditionalGeneration.from_pretrained(tmp_path / "base")
    reloaded = load_lora(base, tmp_path / "adapter").eval()
    with torch.no_grad():
        got = reloaded(**batch)
    assert torch.equal(got.logits, expected.logits)
    assert torch.equal(got.number_predictions, expected.number_predictions)
    merged = reloaded.merge_and_unload()
    assert type(merged) is DriveCodeVLMForConditionalGeneration
    with torch.no_grad():
        merged_out = merged(**batch)
    torch.testing.assert_close(merged_out.logits, expected.logits, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(
        merged_out.number_predictions, expected.number_predictions, rtol=1e-5, atol=1e-5
    )


def _text_and_images():
    return {"text": [driving_conversation()], "images": [random_image()]}


@pytest.mark.parametrize("base", ["llama", "gpt2"])
def test_lora_on_a_text_only_drivecode_model(tmp_path, base):
    model = tiny_model(base)
    model.save_pretrained(tmp_path / "base")
    tied = base == "gpt2"  # GPT-2's head is tied to its embeddings, the tiny Llama's is not
    embedding = model.get_input_embeddings()
    assert (model.get_output_embeddings().weight is embedding.weight) == tied
    new_ids = new_token_ids(model)
    before = embedding.weight[new_ids].detach().clone()
    config = lora_config(model, r=2)
    assert config.modules_to_save == ["number_projector", "number_head"]
    # A tied head gets the embedding's rows through PEFT's tied adapter, so only the embedding is named.
    assert len(config.trainable_token_indices) == (1 if tied else 2)
    peft_model = apply_lora(model, r=2, verbose=False)
    # The tie was shown to PEFT for the build only: nothing of it stays on the model; the config says what the LM does.
    assert "_tied_weights_keys" not in model.__dict__ and model.config.tie_word_embeddings is tied
    head_adapters = [n for n, _ in peft_model.named_modules() if n.endswith("lm_head.token_adapter")]
    assert head_adapters, "the LM head has no token adapter: its new rows would not follow the embedding's"
    ids, values = number_batch()
    losses = _fine_tune(peft_model, {"input_ids": ids, "number_values": values, "labels": ids}, steps=8)
    assert losses[-1] < losses[0]
    with torch.no_grad():
        expected = peft_model(input_ids=ids, number_values=values).logits
    peft_model.save_pretrained(tmp_path / "adapter")
    reloaded = load_lora(type(model).from_pretrained(tmp_path / "base"), tmp_path / "adapter").eval()
    with torch.no_grad():
        torch.testing.assert_close(
            reloaded(input_ids=ids, number_values=values).logits, expected, rtol=1e-6, atol=1e-6
        )
    # A PEFT wrapper is refused at once, naming the two ways out (before: "the written checkpoint lacks
    # config.json ..." after writing its adapters).
    with pytest.raises(ValueError, match=r"got a PEFT model .*merge_and_unload\(\)` for a full folder"):
        save_drivecode_folder(peft_model, None, tmp_path / "refused")
    assert not (tmp_path / "refused").exists()
    merged = peft_model.merge_and_unload()
    with torch.no_grad():
        merged_logits = merged(input_ids=ids, number_values=values).logits
    torch.testing.assert_close(merged_logits, expected, rtol=1e-5, atol=1e-5)
    # The new rows were trained, and a tied head still shares them.
    assert not torch.equal(merged.get_input_embeddings().weight[new_ids], before)
    assert (merged.get_output_embeddings().weight is merged.get_input_embeddings().weight) == tied


def test_trainer_lora_fine_tune_on_llava_format_image_data(tmp_path):
    """The docs' recipe: LLaVA-format rows with images, `DriveCodeVLMCollator`, `DriveCodeTrainer` with gradient
    accumulation, LoRA."""
    from transformers import TrainingArguments

    from drivecode_hf.pretrained_base import DriveCodeVLMCollator
    from drivecode_hf.training.trainer import DriveCodeTrainer

    torch.manual_seed(0)
    model, processor = wrap_pretrained_vlm(*tiny_llava_next())
    rows = [
        {
            "conversations": [
                {
                    "from": "human",
                    "value": f"<image>\nThe ego car drives at {10 + i} m/s. Predict the speed.",
                },
                {"from": "gpt", "value": f"The speed will be {11 + i} m/s."},
            ],
            "images": [random_image(20 + i, 30, i)],
        }
        for i in range(4)
    ]
    args = TrainingArguments(
        output_dir=str(tmp_path / "trainer"), max_steps=8, per_device_train_batch_size=1, learning_rate=1e-2,
        gradient_accumulation_steps=2, logging_steps=1, save_strategy="no", report_to=[], use_cpu=True,
        remove_unused_columns=False,
    )  # fmt: skip
    trainer = DriveCodeTrainer(
        model=apply_lora(model, r=4, verbose=False),
        args=args,
        train_dataset=rows,
        data_collator=DriveCodeVLMCollator(processor),
    )
    trainer.train()
    logs = [entry for entry in trainer.state.log_history if "loss" in entry]
    losses = [entry["loss"] for entry in logs]
    assert len(losses) == 8 and losses[-1] < losses[0], losses
    weight = model.config.number_loss_weight
    for entry in logs:  # the window's parts add up to the window's loss
        assert entry["lm_loss"] + weight * entry["number_loss"] == pytest.approx(entry["loss"], rel=1e-3)


def test_lora_with_activation_checkpointing_reaches_adapters_and_number_path():
    model, processor = wrap_pretrained_vlm(*tiny_llava_next())
    model.activation_checkpointing_enable(activation_checkpointing_kwargs={"use_reentrant": True})
    peft_model = apply_lora(model, r=2, verbose=False)
    peft_model.train()
    peft_model(**_batch(processor)).loss.backward()
    without = [
        name
        for name, p in peft_model.named_parameters()
        if p.requires_grad and not (p.grad is not None and p.grad.abs().sum() > 0)
    ]
    # LoRA A gets no gradient while B is still zero (PEFT's init), and the input row of `<number_token>` is never
    # read in `drivecode` mode (the projector replaces it); everything else trains through the checkpoints.
    assert all("lora_A" in name or "embed_tokens.token_adapter" in name for name in without), without
    assert len(without) < sum(p.requires_grad for p in peft_model.parameters())


@pytest.mark.parametrize("base", ["llama", "gpt2"])
def test_plain_peft_loads_the_adapters_as_they_were_trained(tmp_path, base):
    """Where `drivecode_hf` is absent (a remote-code model), adapters load with plain PEFT (`PeftModel.from_pretrained`,
    no `peft_sees_tied_head`): the config declares the wrapped LM's tie, so a tied head (GPT-2) gets its tied token
    adapter and the loaded model computes what was trained (before: logits off by ~3, the head read the old rows)."""
    from peft import PeftModel, get_peft_model

    from drivecode_hf import DriveCodeForCausalLM

    model = tiny_model(base)
    tied = base == "gpt2"
    assert model.config.tie_word_embeddings is tied
    model.save_pretrained(tmp_path / "base")
    assert DriveCodeForCausalLM.from_pretrained(tmp_path / "base").config.tie_word_embeddings is tied
    peft_model = apply_lora(model, r=2, verbose=False)
    ids, values = number_batch()
    _fine_tune(peft_model, {"input_ids": ids, "number_values": values, "labels": ids}, steps=6, lr=3e-2)
    with torch.no_grad():
        expected = peft_model(input_ids=ids, number_values=values)
    peft_model.save_pretrained(tmp_path / "adapter")
    plain = PeftModel.from_pretrained(
        DriveCodeForCausalLM.from_pretrained(tmp_path / "base"), tmp_path / "adapter"
    )
    with torch.no_grad():
        got = plain.eval()(input_ids=ids, number_values=values)
    torch.testing.assert_close(got.logits, expected.logits, rtol=1e-6, atol=1e-6)
    torch.testing.assert_close(got.number_predictions, expected.number_predictions, rtol=1e-6, atol=1e-6)
    # A bare `get_peft_model` with the recipe gives a tied head its adapter too.
    fresh = tiny_model(base)
    bare = get_peft_model(fresh, lora_config(fresh, r=2))
    head_adapters = [n for n, _ in bare.named_modules() if n.endswith("lm_head.token_adapter")]
    assert head_adapters


@pytest.mark.parametrize("mode", ["drivecode", "text", "xval", "variant", "variant2"])
def test_the_printed_trainable_share_counts_only_parameters_that_get_a_gradient(mode, capsys):
    """Every arm keeps both number modules in `modules_to_save` (the same adapters and optimiser state), but the text
    arm runs neither: they were counted as trainable in the printed share (16.7 % for 12.1 % that train)."""
    from drivecode_hf.lora import trainable_share

    model = tiny_model("llama", number_mode=mode)
    assert lora_config(model, r=2).modules_to_save == ["number_projector", "number_head"]
    peft_model = apply_lora(model, r=2)
    input_ids, number_values = number_batch()
    numbers = {} if mode == "text" else {"number_values": number_values}
    peft_model.train()
    peft_model(input_ids=input_ids, labels=input_ids, **numbers).loss.backward()
    named = [(n, p) for n, p in peft_model.named_parameters() if ".original_module." not in f".{n}"]
    with_gradient = sum(p.numel() for _, p in named if p.grad is not None)
    trainable, total, percent = trainable_share(peft_model)
    assert (
        trainable == with_gradient
        and f"trainable params {trainable:,} of {total:,}" in capsys.readouterr().out
    )


def test_lora_on_an_opt_base_targets_its_blocks_not_its_embedding_projections():
    # OPT-350m projects its 512-wide embeddings into 1024-wide layers and back (`project_in` / `project_out`, the
    # decoder's own children): the recipe put adapters on both, though it adapts only the blocks' attention and MLP
    # (the embeddings and the heads that `project_out` feeds stay frozen).
    import copy

    from _helpers_processor import driving_tokenizer
    from transformers import OPTConfig, OPTForCausalLM

    from drivecode_hf import wrap_pretrained_lm

    tokenizer = copy.deepcopy(driving_tokenizer())
    config = OPTConfig(vocab_size=len(tokenizer), hidden_size=32, word_embed_proj_dim=16, ffn_dim=64,
                       num_hidden_layers=1, num_attention_heads=4, max_position_embeddings=32, pad_token_id=0)  # fmt: skip
    model, _ = wrap_pretrained_lm(OPTForCausalLM(config), tokenizer)
    targets = lora_config(model, r=2).target_modules
    block = "language_model.model.decoder.layers.0."
    names = ["self_attn.k_proj", "self_attn.v_proj", "self_attn.q_proj", "self_attn.out_proj", "fc1", "fc2"]
    assert sorted(targets) == sorted(block + name for name in names)


def test_lora_on_drivecodes_own_vision_path_trains_its_new_image_projector(tmp_path):
    # `wrap_pretrained_vision_lm` builds the image projector new (random): with LoRA it was frozen, so every image
    # reached the LM through a random projection that never trained. It is now trained in full (`modules_to_save`),
    # as the number path is; the tower stays frozen. Saved adapters carry it: a reload gives the same logits.
    from _helpers_model import TINY_TEXT_CONFIGS
    from _helpers_processor import driving_tokenizer
    from test_vision import _save_tiny_siglip, random_images
    from transformers import LlamaConfig, LlamaForCausalLM

    from drivecode_hf.wrapping_vision import wrap_pretrained_vision_lm

    tokenizer = driving_tokenizer()
    torch.manual_seed(0)
    lm_config = {k: v for k, v in TINY_TEXT_CONFIGS["llama"].items() if k != "model_type"}
    lm_config["vocab_size"] = len(tokenizer)
    LlamaForCausalLM(LlamaConfig(**lm_config)).save_pretrained(tmp_path / "lm")
    tokenizer.save_pretrained(tmp_path / "lm")
    _save_tiny_siglip(tmp_path / "siglip")

    def wrapped():  # (the same base each time: its image_newline, which no adapter holds, is random)
        torch.manual_seed(1)
        return wrap_pretrained_vision_lm(tmp_path / "lm", tmp_path / "siglip")

    model, processor = wrapped()
    projector_before = {
        n: p.detach().clone() for n, p in model.vision.multi_modal_projector.named_parameters()
    }
    peft_model = apply_lora(model, r=2, verbose=False)
    trainable = {name for name, p in peft_model.named_parameters() if p.requires_grad}
    assert any(".vision.multi_modal_projector.modules_to_save." in name for name in trainable)
    assert not any(".vision_tower." in name for name in trainable)
    pixels = processor.image_processor(random_images([(40, 80)]), return_tensors="pt")
    ids = torch.tensor([[20] + [model.config.image_token_id] * 52 + [21, 22, 23]])
    batch = dict(input_ids=ids, labels=ids, **pixels)
    losses = _fine_tune(peft_model, batch, steps=3)
    assert losses[-1] < losses[0]
    trained = peft_model.base_model.model.vision.multi_modal_projector.modules_to_save["default"]
    assert any(not torch.equal(p, projector_before[n]) for n, p in trained.named_parameters())
    save_lora(peft_model, processor, tmp_path / "adapters")
    with torch.no_grad():
        expected = peft_model(**batch).logits
        reloaded = load_lora(wrapped()[0], tmp_path / "adapters").eval()
        torch.testing.assert_close(reloaded(**batch).logits, expected)


def test_save_lora_card_declares_no_base_model_that_is_no_hub_id(tmp_path):
    """PEFT's README.md declared the base's `_name_or_path` as `base_model`: `''` for a model built here (wrapped,
    or from a config), with the tag `base_model:adapter:`; the Hub refuses a README whose `base_model` is empty.
    Now such a base (or a local folder's path) is left out; a Hub id stays, with its tag."""
    from types import SimpleNamespace

    from huggingface_hub import ModelCard

    processor = SimpleNamespace(save_pretrained=lambda folder: None)  # (the card is the adapters' save's)
    for name, declared in (("", None), (str(tmp_path), None), ("user/drivecode-base", "user/drivecode-base")):
        model = tiny_model("llama")
        model.config._name_or_path = name
        folder = tmp_path / f"adapter-{len(name)}"
        save_lora(apply_lora(model, r=2, verbose=False), processor, folder)
        data = ModelCard.load(folder / "README.md").data
        assert data.get("base_model") == declared, (name, data.to_dict())
        tags = data.get("tags") or []
        assert ("lora" in tags) and all(t != "base_model:adapter:" for t in tags), tags
        assert data.get("pipeline_tag") == "text-generation"  # (a text model's adapters: PEFT's, kept)
