"""Number-aware generation for DriveCode: the paper's collaboration of the number head and the LM head.

Owns `DriveCodeGenerationMixin` (the decoding loop), `DriveCodeGenerateOutput` (what `generate` returns with
`return_dict_in_generate=True`) and `DriveCodeTextStreamer` (text with the numbers written in, as they are
produced). It does not own the model (`modeling_drivecode.py`) nor text and number formatting (the processor).

At every step the LM head picks the next token; when that token is `<number_token>`, the number head's scalar
at the same position is its value. The value is recorded in `number_values` (aligned with `sequences`, NaN
elsewhere) and, at the next step, enters the model through the number projector (or scales the token's
embedding in `xval` mode), with the KV cache kept.

How it plugs into transformers: `generate` is the stock one (logits processors, stopping criteria, cache and
mask preparation, `max_new_tokens`, EOS, streamers all stock); greedy search and sampling dispatch to
`_sample`, which this mixin overrides. In `text` mode `_sample` is the stock loop, untouched. Beam search,
assisted decoding, continuous batching, token healing and the decoding methods moved to the Hub cannot carry the
numbers and raise.

Fast decoding: a cached decode step does only what its numbers need. Its inputs are prepared by the wrapped
LM's own `prepare_inputs_for_generation`, as its stock `generate` would; its one fed token is embedded by
`embed_inputs` (the projector runs only when a row feeds a number), the wrapped LM runs on that embedding
without the wrapper's forward, and the number head runs on the LM's last hidden state only after a row chose
`<number_token>` (the step's one host sync tells); an eager step reads that state through a forward hook on the
LM's decoder rather than transformers' per-layer output capture. With a compileable cache
(`cache_implementation="static"`, ...) and `compile_config`, under the stock auto-compile criteria and warnings,
the LM's step is the LM's own `get_compiled_call`, always on `inputs_embeds`, so it compiles once (on a GPU the
default `CompileConfig` also captures CUDA graphs; checked on CPU only). Steps without a cache, or asked for
hidden states with a head to run, run the whole forward instead, which is graph-safe and free of host syncs (the
values are checked once, at entry and in the eager prefill): compiled, the number path is then in its graph. Not
done here: the stock loop's deferred stop check (one host sync less per step, which the stock loop uses only on a
GPU with a compiled step).

This file travels with every saved checkpoint (remote code): it imports only torch and transformers.
"""

from __future__ import annotations

import contextvars
import functools
import math
from dataclasses import dataclass
from typing import Any

import torch
from torch import nn
from transformers import GenerationMixin
from transformers.generation import GenerateDecoderOnlyOutput, GenerationMode
from transformers.generation.streamers import BaseStreamer
from transformers.utils import has_file, logging

logger = logging.get_logger(__name__)

__all__ = [
    "DriveCodeGenerateOutput",
    "DriveCodeGenerationMixin",
    "DriveCodeTextStreamer",
    "drop_foreign_compiled_call",
    "last_hidden_state_request",
    "number_values_need_checks",
    "step_number_values",
]


def _warn_token_identity_penalties(generation_config) -> None:
    """Stock repetition penalties key on token ids, and every number is the one `<number_token>` id."""
    active = [
        f"{name}={value}"
        for name, value, neutral in (
            ("no_repeat_ngram_size", generation_config.no_repeat_ngram_size, (None, 0)),
            ("repetition_penalty", generation_config.repetition_penalty, (None, 1.0)),
        )
        if value not in neutral
    ]
    if active:
        logger.warning_once(
            f"DriveCodeForCausalLM.generate: {', '.join(active)} treats every number as the same token "
            "(`<number_token>`), whatever its value: a second waypoint pair or a number the prompt already holds "
            "can be blocked or penalised. See docs/generation.md."
        )


# `output_hidden_states` as an index list (transformers' output capturing keeps only those layers): the number head
# reads the wrapped LM's last hidden state, after its final norm.
LAST_HIDDEN_STATE = [-1]


def last_hidden_state_request(text_config) -> bool | list[int]:
    """What to ask the wrapped LM (`output_hidden_states`) for its last hidden state: `LAST_HIDDEN_STATE`, or all of
    them (`True`) for an LM whose output capture resolves -1 against fewer layer calls than it makes. transformers
    5.27.1's Dory runs its recurrent layers `n_recurrent_loops` times and counts `num_hidden_layers`: `[-1]` kept a
    middle layer's state and left the last None (the number path raised TypeError). With `True` the last is the
    decoder's output, as for every LM."""
    if (
        getattr(text_config, "model_type", None) == "dory"
        and getattr(text_config, "n_recurrent_loops", 1) != 1
    ):
        return True
    return LAST_HIDDEN_STATE


@dataclass
class DriveCodeGenerateOutput(GenerateDecoderOnlyOutput):
    r"""
    [`~generation.GenerateDecoderOnlyOutput`] plus the numbers.

    number_values (`torch.FloatTensor` of shape `(batch_size, sequence_length)`):
        Aligned with `sequences`: the value of every `<number_token>` (the prompt's as given, the generated ones
        as the number head predicted them), NaN at every other position.
    """

    number_values: torch.FloatTensor | None = None


def step_number_values(number_values: torch.Tensor, total_length: int, step_length: int) -> torch.Tensor:
    """The values of the last `step_length` positions of a `total_length`-long sequence.

    `number_values` covers the first `number_values.shape[1]` positions. The DriveCode loop keeps it full-length,
    so this is a view; a loop that does not extend it (a user's `custom_generate`) gets NaN for the positions it
    generated, which the model rejects at a `<number_token>` instead of silently reading a stale value.
    """
    known = number_values.shape[1]
    start = total_length - step_length
    if known == total_length:
        return number_values[:, start:]  # (batch, step_length)
    if known > total_length:
        raise ValueError(
            f"DriveCodeForCausalLM: number_values covers {known} positions but the step's input_ids end at "
            f"{total_length}; this happens with `prefill_chunk_size`, which number-aware generation does not support."
        )
    step = number_values.new_full((number_values.shape[0], step_length), float("nan"))  # (batch, step_length)
    if known > start:
        step[:, : known - start] = number_values[:, start:]
    return step


def _with_columns(number_values: torch.Tensor, columns: list[torch.Tensor]) -> torch.Tensor:
    """`number_values` `(batch, seq)` extended by `columns`, one `(batch,)` tensor per generated position."""
    return torch.cat([number_values, torch.stack(columns, dim=1)], dim=1) if columns else number_values


# True while the DriveCode loop runs a decode step's forward: the values it feeds are the number head's (finite by
# construction, NaN elsewhere) and the prompt's were checked at entry and prefill, so the forward skips its
# per-step checks (each a host sync). Not around the logits processors and stopping criteria, whose own model calls
# are checked; a context variable, so that other threads' calls are checked too.
_DECODE_VALUES_TRUSTED: contextvars.ContextVar[bool] = contextvars.ContextVar(
    "drivecode_decode_values_trusted", default=False
)


class _LastHiddenStateSink:
    """Where the forward or loop running in this context wants the wrapped LM's last hidden state (`[tensor]`, filled
    by `_keep_last_hidden_state`), None elsewhere: a context variable, so that concurrent calls on one model keep
    their own, and, while compiling or exporting (which cannot trace a context variable), an attribute set within the
    graph (as transformers' own output capture does; a value set outside a graph reads as None inside it)."""

    def __init__(self) -> None:
        self._context = contextvars.ContextVar("drivecode_last_hidden_state", default=None)
        self._in_graph = None

    def get(self) -> list | None:
        return self._in_graph if torch.compiler.is_compiling() else self._context.get()

    def set(self, sink: list | None):
        if torch.compiler.is_compiling():
            self._in_graph = sink
            return None
        return self._context.set(sink)

    def reset(self, token) -> None:
        if token is None:
            self._in_graph = None
        else:
            self._context.reset(token)


_LAST_HIDDEN_STATE_SINK = _LastHiddenStateSink()


def _keep_last_hidden_state(module: nn.Module, args: tuple, output: Any) -> None:
    """Forward hook on the wrapped LM's decoder: keeps its output's `last_hidden_state` for the forward or loop
    running in this context (a no-op in any other call)."""
    sink = _LAST_HIDDEN_STATE_SINK.get()
    if sink is not None:
        sink[0] = getattr(output, "last_hidden_state", None)


# Decode-step inputs that only the wrapper's forward reads (images enter at prefill; the rest are training inputs).
_WRAPPER_ONLY_INPUTS = frozenset(
    (
        "pixel_values",
        "image_sizes",
        "pixel_attention_mask",
        "number_pair_ids",
        "labels",
        "output_number_predictions",
    )
)


def drop_foreign_compiled_call(module: nn.Module) -> None:
    """Drop `module`'s cached compiled call when it was compiled for another module, so that `get_compiled_call`
    compiles one for `module` itself.

    transformers 5.27.1 caches `torch.compile(module.__call__)` as `module._compiled_call`, and `copy.deepcopy` of a
    model shares that function (functions are copied by reference): the copy's compiled steps would run the
    original's weights, silently. The compiled function wraps the bound `__call__` it was made of (`__wrapped__`,
    checked against torch 2.13), whose `__self__` names its module.
    """
    compiled = module.__dict__.get("_compiled_call")
    if (
        compiled is not None
        and getattr(getattr(compiled, "__wrapped__", None), "__self__", module) is not module
    ):
        del module._compiled_call


def _word_embedding_function(embeddings: nn.Module):
    """`embeddings` (the input embeddings), or, where it is a plain `nn.Embedding` that runs as built (no hook,
    replaced `forward` or `max_norm`, no global module hook), its `forward` as `torch.embedding` on its weight bound
    now: the same op and values (`F.embedding` calls it so), without the module call (~5 us a step on a small CPU).
    A decode step embeds its token with it; a subclass (scaled embeddings), PEFT's wrapper or accelerate's hooks
    keep the module."""
    from torch.nn.modules import module as torch_module

    if (
        type(embeddings) is not nn.Embedding
        or embeddings.max_norm is not None  # (renormalises the weight in place)
        or embeddings._forward_hooks
        or embeddings._forward_pre_hooks
        or "forward" in vars(embeddings)
        or torch_module._global_forward_hooks
        or torch_module._global_forward_pre_hooks
    ):
        return embeddings
    padding_idx = -1 if embeddings.padding_idx is None else embeddings.padding_idx
    return functools.partial(
        torch.embedding,
        embeddings.weight,
        padding_idx=padding_idx,
        scale_grad_by_freq=embeddings.scale_grad_by_freq,
        sparse=embeddings.sparse,
    )


def number_values_need_checks() -> bool:
    """Whether the forward validates `number_values`: not while compiling or exporting (a data-dependent branch
    would break the graph), nor inside the DriveCode loop's decode steps (validated once at entry)."""
    return not torch.compiler.is_compiling() and not _DECODE_VALUES_TRUSTED.get()


# The generation modes this loop runs or refuses itself (`_sample`, `_beam_search`, `_assisted_decoding`).
_LOOP_MODES = (
    GenerationMode.GREEDY_SEARCH,
    GenerationMode.SAMPLE,
    GenerationMode.BEAM_SEARCH,
    GenerationMode.BEAM_SAMPLE,
    GenerationMode.ASSISTED_GENERATION,
)


def _number_loop_error(config, what: str) -> ValueError:
    return ValueError(
        f"DriveCodeForCausalLM.generate: {what} cannot feed the number head's values back through the number path "
        f"(number_mode={config.number_mode!r}), so it is not supported. Use greedy search or sampling "
        f"(num_beams=1, no assistant), or number_mode='text'."
    )


class DriveCodeGenerationMixin(GenerationMixin):
    """`GenerationMixin` whose greedy/sampling loop records and feeds back the number head's values.

    Every stock logits processor, stopping criterion (`max_new_tokens`, EOS, `stop_strings` with `tokenizer=`,
    `max_time`, custom ones), streamer and cache works, as do left-padded batches, `num_return_sequences` with
    sampling, and restarting from a returned cache (pass `sequences`, `number_values` and `cache` back in).
    """

    # ----------------------------------------------------------------------------------------------------------
    # Entry point: stock `generate`, plus the prompt's numbers for a number-aware streamer.
    def generate(self, *args: Any, **kwargs: Any):
        """Stock [`~generation.GenerationMixin.generate`]; with `return_dict_in_generate=True` the output is a
        [`DriveCodeGenerateOutput`] (adds `number_values`, aligned with `sequences`) in the number modes."""
        streamer = kwargs.get("streamer")
        if streamer is not None and hasattr(streamer, "set_prompt_number_values"):
            streamer.set_prompt_number_values(kwargs.get("number_values"))
        return super().generate(*args, **kwargs)

    def _has_number_loop(self) -> bool:
        # `text` embeds `<number_token>` as a word and has no number head: nothing to carry, stock behaviour.
        return self.config.uses_number_path

    def _supports_default_dynamic_cache(self) -> bool:
        # Asked by the stock `generate` (5.27.1: by class name) before it builds a `DynamicCache`: the wrapped LM's
        # answer, since it runs on that cache. MiniMax's linear attention builds its own cache in its forward and
        # refuses any other; asked of this wrapper's name, `generate` raised "MiniMax uses cache of its own".
        return self.language_model._supports_default_dynamic_cache()

    # ----------------------------------------------------------------------------------------------------------
    # transformers 5.27.1 internals: `generate` dispatches greedy/sampling to `_sample`, beam search to
    # `_beam_search`, assisted decoding to `_assisted_decoding`, continuous batching (`generate_batch`,
    # `cache_implementation="paged"`) to the public `init_continuous_batching`, and the Hub-moved methods through
    # `_get_deprecated_gen_repo` and `load_custom_generate`; the loop below calls `_valid_auto_compile_criteria`,
    # `_prefill`, `_update_model_kwargs_for_generation`, `_has_unfinished_sequences` (and the public
    # `get_compiled_call`, whose cache `_compiled_call` `drop_foreign_compiled_call` reads) and reads
    # `generation_config._pad_token_tensor` as the stock `_sample` does. These are the only places this module
    # depends on transformers' private names. (The default length's cap and `MaxLengthCriteria`'s warning read
    # `config.max_position_embeddings`, which the config forwards to the wrapped model's.)
    def _beam_search(self, *args: Any, **kwargs: Any):
        if self._has_number_loop():
            raise _number_loop_error(self.config, "beam search (num_beams > 1)")
        return super()._beam_search(*args, **kwargs)

    def _assisted_decoding(self, *args: Any, **kwargs: Any):
        if self._has_number_loop():
            raise _number_loop_error(
                self.config, "assisted decoding (assistant_model / prompt_lookup_num_tokens)"
            )
        return super()._assisted_decoding(*args, **kwargs)

    def init_continuous_batching(self, *args: Any, **kwargs: Any):
        # The entry point of continuous batching (`generate_batch` and `generate(cache_implementation="paged")` come
        # here too): its loop runs the model on token ids alone, so a prompt's numbers failed the request in the
        # manager's thread (`generate` then returned the prompt alone) and a generated number had no value.
        if self._has_number_loop():
            raise _number_loop_error(
                self.config, "continuous batching (generate_batch / cache_implementation='paged')"
            )
        return super().init_continuous_batching(*args, **kwargs)

    def heal_tokens(self, input_ids: torch.LongTensor, tokenizer=None) -> torch.LongTensor:
        # Stock healing decodes the prompt with `skip_special_tokens=True` and tokenizes that text again: every
        # `<number_token>` is dropped, and with it its value (then the ids no longer line up with `number_values`).
        if self._has_number_loop():
            raise ValueError(
                "DriveCodeForCausalLM.generate: token_healing=True re-tokenizes the prompt from its decoded text, "
                "which drops every <number_token> and so the prompt's numbers; it is not supported in "
                f"number_mode={self.config.number_mode!r}. Leave token_healing off, or use number_mode='text'."
            )
        return super().heal_tokens(input_ids, tokenizer)

    def _get_deprecated_gen_repo(self, generation_mode, trust_remote_code, custom_generate=None):
        # The decoding methods moved to the Hub (contrastive search, DoLa, group / constrained beam search): refused
        # here, before the stock check asks for `trust_remote_code=True`, which would only lead to this refusal.
        if self._has_number_loop() and custom_generate is None and generation_mode not in _LOOP_MODES:
            raise _number_loop_error(
                self.config, f"{generation_mode.value.replace('_', ' ')} (a decoding method on the Hub)"
            )
        return super()._get_deprecated_gen_repo(generation_mode, trust_remote_code, custom_generate)

    def load_custom_generate(self, pretrained_model_name_or_path=None, trust_remote_code=None, **kwargs):
        # `from_pretrained(..., trust_remote_code=True)` also calls this on the checkpoint (a folder or a Hub repo) to
        # look for a `custom_generate/`, and goes on only on OSError: where there is none, raise it as the stock
        # method does. Where there is one, the number loop refuses it before any of its code is fetched or run.
        if not self._has_number_loop():
            return super().load_custom_generate(pretrained_model_name_or_path, trust_remote_code, **kwargs)
        if pretrained_model_name_or_path is None or not has_file(
            pretrained_model_name_or_path, "custom_generate/generate.py", **kwargs
        ):
            raise OSError(
                f"`{pretrained_model_name_or_path}` does not contain a `custom_generate` subdirectory with a "
                "`generate.py` file, can't load the custom generate function."
            )
        raise _number_loop_error(
            self.config, f"the decoding method of {pretrained_model_name_or_path!r} (custom_generate)"
        )

    def _sample(
        self,
        input_ids: torch.LongTensor,
        logits_processor,
        stopping_criteria,
        generation_config,
        synced_gpus: bool = False,
        streamer: BaseStreamer | None = None,
        **model_kwargs,
    ) -> DriveCodeGenerateOutput | torch.LongTensor:
        # Checked once here: the decode steps skip the forward's checks, and a learned position table (GPT-2)
        # would otherwise fail with an IndexError at the step that runs past it. The last new token is never fed
        # back, so `max_length - 1` positions are used, as in the stock loop.
        limit = self.learned_position_limit()
        if limit is not None and generation_config.max_length is not None:
            # A restart from a cache may pass only the new tokens (the attention mask then covers the whole
            # sequence): the cached positions count too, as the stock `_prefill` tells the two forms apart.
            cache, mask = model_kwargs.get("cache"), model_kwargs.get("attention_mask")
            mask_length = (
                mask.shape[1] if mask is not None else getattr(generation_config, "_mask_length", -1)
            )
            cached = cache.get_seq_length() if cache is not None else 0
            # With `inputs_embeds` the prefill feeds every embedding, and `max_length` counts only the given ids
            # (none when the embeddings come alone) besides the new tokens.
            embeds = model_kwargs.get("inputs_embeds")
            if embeds is not None or mask_length == input_ids.shape[1]:
                cached = 0  # the whole sequence was given
            new_tokens = generation_config.max_length - input_ids.shape[1]
            prompt = cached + (embeds.shape[1] if embeds is not None else input_ids.shape[1])
            fed = prompt + new_tokens - 1
            if fed > limit:
                if embeds is not None:
                    given = f"{embeds.shape[1]} inputs_embeds positions"
                else:
                    given = (
                        f"{cached} cached + {input_ids.shape[1]} given" if cached else f"{input_ids.shape[1]}"
                    )
                    given += " tokens"
                raise ValueError(
                    f"DriveCodeForCausalLM.generate: the prompt ({given}) plus the new tokens ({new_tokens}) feed "
                    f"{fed} positions but the wrapped {self.config.text_config.model_type} has {limit} "
                    f"(max_position_embeddings); lower max_new_tokens to at most {max(0, limit + 1 - prompt)} or "
                    "truncate the prompt."
                )
        if not self._has_number_loop():
            return super()._sample(
                input_ids,
                logits_processor=logits_processor,
                stopping_criteria=stopping_criteria,
                generation_config=generation_config,
                synced_gpus=synced_gpus,
                streamer=streamer,
                **model_kwargs,
            )
        _warn_token_identity_penalties(generation_config)
        return self._sample_with_numbers(
            input_ids,
            logits_processor,
            stopping_criteria,
            generation_config,
            synced_gpus,
            streamer,
            **model_kwargs,
        )

    # ----------------------------------------------------------------------------------------------------------
    def _sample_with_numbers(
        self,
        input_ids: torch.LongTensor,
        logits_processor,
        stopping_criteria,
        generation_config,
        synced_gpus: bool,
        streamer: BaseStreamer | None,
        **model_kwargs,
    ) -> DriveCodeGenerateOutput | torch.LongTensor:
        """Greedy search / sampling as in the stock `_sample`, with the number head's values recorded and fed back.

        A cached decode step embeds its one token (`embed_inputs`) and runs the wrapped LM on it, or the LM's
        compiled call with a compileable cache and `compile_config` (the stock auto-compile path); the other
        steps run the forward, which is graph-safe. The inputs are validated once, here and by the eager prefill;
        the steps after it feed only the head's values, so they skip the forward's checks (host syncs).
        """
        config = self.config
        if generation_config.get_generation_mode() not in (
            GenerationMode.GREEDY_SEARCH,
            GenerationMode.SAMPLE,
        ):
            raise _number_loop_error(
                config, f"generation mode {generation_config.get_generation_mode().value!r}"
            )
        if generation_config.prefill_chunk_size is not None:
            raise _number_loop_error(config, f"prefill_chunk_size={generation_config.prefill_chunk_size}")
        if generation_config.guidance_scale is not None and generation_config.guidance_scale != 1:
            # The stock processor runs the model a second time, on ids only: its `<number_token>`s have no values.
            raise _number_loop_error(
                config, f"classifier-free guidance (guidance_scale={generation_config.guidance_scale})"
            )
        number_token_id = config.number_token_id
        if number_token_id is None:
            raise ValueError(
                f"DriveCodeForCausalLM.generate: number_mode={config.number_mode!r} needs config.number_token_id."
            )
        uses_head = config.uses_number_head

        # Set by `generate` (5.27.1); the stock `_sample` reads it the same way.
        pad_token_id = generation_config._pad_token_tensor
        return_dict_in_generate = generation_config.return_dict_in_generate
        output_scores = return_dict_in_generate and generation_config.output_scores
        output_logits = return_dict_in_generate and generation_config.output_logits
        output_attentions = return_dict_in_generate and generation_config.output_attentions
        output_hidden_states = return_dict_in_generate and generation_config.output_hidden_states
        scores = () if output_scores else None
        raw_logits = () if output_logits else None
        attentions = () if output_attentions else None
        hidden_states = () if output_hidden_states else None
        has_eos_stopping_criteria = any(hasattr(criteria, "eos_token_id") for criteria in stopping_criteria)
        do_sample = generation_config.do_sample

        batch_size, prompt_length = input_ids.shape
        device = input_ids.device
        if pad_token_id is not None:
            pad_token_id = pad_token_id.to(device)
        model_kwargs["number_values"] = self._generation_number_values(
            input_ids, model_kwargs.get("number_values"), model_kwargs.get("inputs_embeds")
        )
        number_values = model_kwargs["number_values"]
        # One column reused for every step of a mode without a number head.
        nan_column = torch.full((batch_size,), float("nan"), dtype=torch.float32, device=device)

        # `generate` has already put the prompt ids; a number-aware streamer got their values beforehand.
        streams_numbers = streamer is not None and getattr(streamer, "accepts_number_values", False)

        unfinished_sequences = torch.ones(batch_size, dtype=torch.long, device=device)
        this_peer_finished = False
        use_cache = model_kwargs.get("use_cache", True)

        # Stock auto-compile (criteria, warnings, `compile_config`): a compileable cache on an accelerator, or
        # `CompileConfig._compile_all_devices` elsewhere. The prefill stays eager, as in the stock loop.
        is_compiled = self._valid_auto_compile_criteria(model_kwargs, generation_config)

        # A compiled loop's decode steps ask the LM for its last hidden state, and so does its (eager) prefill, so
        # that transformers installs its capture hooks outside the graph (an eager forward takes that state from a
        # hook on the decoder and installs none; see `_hooked_decoder`).
        ask_at_prefill = is_compiled and model_kwargs.get("output_hidden_states") is None
        if ask_at_prefill:
            model_kwargs["output_hidden_states"] = last_hidden_state_request(self.config.text_config)
        # transformers 5.27.1: `_prefill` slices the prompt when restarting from a cache; `prepare_inputs_for_
        # generation` slices `number_values` to the same positions. The prefill checks the prompt's values.
        outputs = self._prefill(
            input_ids, generation_config, model_kwargs, is_first_iteration=not generation_config.is_assistant
        )
        if ask_at_prefill:
            del model_kwargs["output_hidden_states"]
        prefill_consumed = False
        # From here on the loop holds the values itself and gives each step its own; `number_pair_ids` (a training
        # input the processor returns) served the prefill only. The values each step chooses, one `(batch,)` column
        # a step, are kept in `new_columns` and joined to `number_values` only where a step needs the whole row (one
        # that runs the forward) and at the end: a cached step feeds the last column only (two ops less a step).
        del model_kwargs["number_values"]
        model_kwargs.pop("number_pair_ids", None)
        new_columns: list[torch.Tensor] = []
        # A cached decode step does only what its numbers need ("direct" steps). Its one fed token is embedded by
        # `embed_inputs`, which runs the projector only when a row feeds a number (a word step gets no values), and
        # the wrapped LM runs on that embedding, without the wrapper's forward (its checks, config reads and second
        # output object: ~0.1 ms a step on a small CPU). The number head is deferred: it runs on the LM's last hidden
        # state only when a row chose `<number_token>`, which the step's one host sync tells. With a compiled step
        # it is the wrapped LM's own compiled call (`get_compiled_call`) that runs, always on `inputs_embeds`, so it
        # compiles once. Not without a cache (the whole sequence is fed), nor when the caller asked for hidden
        # states with a head to run (the forward returns them as asked); those steps run the forward, compiled
        # when the loop is, with the number path in its graph.
        may_skip_values = use_cache and config.number_embedding != "token"
        defer_head = may_skip_values and uses_head and not model_kwargs.get("output_hidden_states")
        direct_steps = defer_head or (may_skip_values and not uses_head)
        compile_config = generation_config.compile_config
        # The deferred head's and a number step's projector calls (functional when the layers run as built).
        predict_numbers, project_numbers = self._decode_number_path(device.type)
        if direct_steps:
            if is_compiled:
                drop_foreign_compiled_call(self.language_model)  # (a deep copy's LM compiles its own)
                lm_forward = self.language_model.get_compiled_call(compile_config)
            else:
                lm_forward = self.language_model.__call__
            word_embeddings = self.get_input_embeddings()
            # Whether a step whose every row feeds a number may embed with the projector alone (in the word
            # embeddings' dtype, which an `nn.Embedding`'s weight gives); xVal scales the word's embedding instead.
            projector_mode = config.number_embedding == "projector" and hasattr(word_embeddings, "weight")
            embeddings_dtype = word_embeddings.weight.dtype if projector_mode else None
            embed_words = _word_embedding_function(word_embeddings)
            lm_prepare_inputs = self.language_model.prepare_inputs_for_generation
            # For steps with an input only the wrapper reads (`output_number_predictions=True` given to generate).
            model_forward = self.__call__
        else:
            model_forward = self.get_compiled_call(compile_config) if is_compiled else self.__call__
        # (The forward leaves the head's input, the LM's last hidden state, in the loop's sink.)
        step_kwargs_extra = {"output_number_predictions": False} if defer_head else {}
        # A compiled forward keeps one signature (values always given), so that it compiles once.
        skip_word_values = may_skip_values and (direct_steps or not is_compiled)
        step_has_number = True
        # Whether every row's last token is `<number_token>` (batch 1: the token is one): the next step then feeds
        # the projector's output as the embedding, and the head's values are the step's column, without embedding
        # the word and picking with `where` (with the projector on a 2-D column: 14 aten ops a number instead of 26;
        # the same values, up to `project_numbers`' last bit).
        step_only_numbers = False
        # An eager direct step reads the head's input from the forward hook on the LM's decoder that the eager
        # prefill (the forward) checked (`_hooked_decoder`) instead of asking for `output_hidden_states`, whose
        # capture runs a hook on every layer (~1.5% of a tiny model's step in instructions); without that hook every
        # step asks. A compiled step asks: in its graph that costs nothing.
        sink = [None]
        ask_hidden_states, first_decode_step = defer_head, True
        sink_token = _LAST_HIDDEN_STATE_SINK.set(sink)
        step_hidden = None
        try:
            while self._has_unfinished_sequences(this_peer_finished, synced_gpus, device=device):
                if prefill_consumed:
                    # A direct step's inputs are prepared as the wrapped model's own `generate` prepares them, by
                    # its own `prepare_inputs_for_generation`: its masks, its image inputs dropped after the prefill,
                    # and none of the remote-code `cache_position` shim transformers 5.27.1 runs for this wrapper
                    # (`inspect.signature` at every call): ~2% of a tiny model's step in instructions. The values
                    # the step feeds are the last column's.
                    if direct_steps:
                        model_inputs = lm_prepare_inputs(input_ids, next_sequence_length=1, **model_kwargs)
                        if first_decode_step:  # the same inputs come back at every later step
                            direct_steps = not any(
                                model_inputs.get(name) is not None for name in _WRAPPER_ONLY_INPUTS
                            )
                            first_decode_step = False
                            if (
                                ask_hidden_states and not is_compiled
                            ):  # (the prefill has set it up, if it can be)
                                ask_hidden_states = self._hooked_decoder() is None
                    if direct_steps:
                        outputs = self._direct_decode_step(
                            model_inputs,
                            new_columns[-1] if step_has_number else None,
                            step_only_numbers and projector_mode,
                            ask_hidden_states,
                            lm_forward,
                            embed_words,
                            embeddings_dtype,
                            project_numbers,
                        )
                        # Taken now: a logits processor or stopping criterion that calls the model (classifier-free
                        # guidance does) would run the hook again before the head reads it.
                        step_hidden = sink[0]
                    else:
                        number_values = _with_columns(number_values, new_columns)
                        new_columns.clear()
                        model_inputs = self.prepare_inputs_for_generation(
                            input_ids,
                            next_sequence_length=1 if use_cache else None,
                            number_values=None if skip_word_values and not step_has_number else number_values,
                            **model_kwargs,
                        )
                        # Only the step's own forward skips the value checks: a logits processor or stopping
                        # criterion that calls the model gets them.
                        trusted = _DECODE_VALUES_TRUSTED.set(True)
                        try:
                            outputs = model_forward(**{**model_inputs, **step_kwargs_extra}, return_dict=True)
                        finally:
                            _DECODE_VALUES_TRUSTED.reset(trusted)
                        step_hidden = sink[0]
                prefill_consumed = True
                model_kwargs = self._update_model_kwargs_for_generation(
                    outputs, model_kwargs, is_encoder_decoder=False
                )
                if synced_gpus and this_peer_finished:
                    continue

                next_token_logits = outputs.logits[:, -1].to(copy=True, dtype=torch.float32, device=device)
                if uses_head:
                    next_token_scores = logits_processor(input_ids, next_token_logits)
                else:
                    # variant2: answers carry numbers as text and no head could give `<number_token>` a value (a
                    # NaN would reach the projector). Banned before the processors, so that the sampling warpers
                    # (top-k, top-p, min-p) renormalise without it (when it held the mass, they kept it alone and
                    # the ban after them left no token), and after them, so that none can bring it back. The raw
                    # logits (`output_logits`) stay the model's (a copy only where they are kept).
                    banned = next_token_logits.clone() if output_logits else next_token_logits
                    banned[:, number_token_id] = -math.inf
                    next_token_scores = logits_processor(input_ids, banned)
                    next_token_scores[:, number_token_id] = -math.inf
                if return_dict_in_generate:
                    if output_scores:
                        scores += (next_token_scores,)
                    if output_logits:
                        raw_logits += (next_token_logits,)
                    if output_attentions:
                        attentions += (outputs.attentions,)
                    if output_hidden_states:
                        hidden_states += (outputs.hidden_states,)
                # The prefill ran the head; the deferred decode steps did not (a direct step's LM output has none).
                head_deferred = getattr(outputs, "number_predictions", None) is None

                if do_sample:
                    probs = nn.functional.softmax(next_token_scores, dim=-1)
                    next_tokens = torch.multinomial(probs, num_samples=1).squeeze(1)  # (batch,)
                else:
                    next_tokens = torch.argmax(next_token_scores, dim=-1)  # (batch,)
                if has_eos_stopping_criteria:
                    next_tokens = next_tokens * unfinished_sequences + pad_token_id * (
                        1 - unfinished_sequences
                    )

                input_ids = torch.cat([input_ids, next_tokens[:, None]], dim=-1)
                # Stopping criteria see the ids and scores only, so they may run before the values are known.
                unfinished_sequences = unfinished_sequences & ~stopping_criteria(input_ids, scores)
                if may_skip_values:
                    # One host sync for both flags, as the stock loop has one (`max() == 0`, then `bool`) for the
                    # first: the step's tokens and which rows go on, copied to the host together (one `cat`).
                    on_host = torch.cat((next_tokens, unfinished_sequences)).tolist()
                    step_tokens = on_host[:batch_size]
                    step_has_number = number_token_id in step_tokens
                    step_only_numbers = step_has_number and step_tokens.count(number_token_id) == batch_size
                    this_peer_finished = not any(on_host[batch_size:])
                else:
                    this_peer_finished = bool(unfinished_sequences.max() == 0)

                # The head's value at the last position is the number the token just chosen carries.
                if not uses_head or (head_deferred and not step_has_number):
                    next_values = nan_column
                else:
                    if head_deferred:
                        states = getattr(outputs, "hidden_states", None)
                        last_hidden = states[-1] if states else step_hidden  # (batch, seq, d)
                        predicted = predict_numbers(last_hidden[:, -1])  # (batch,)
                    else:
                        predicted = outputs.number_predictions[:, -1]
                    if predicted.dtype != torch.float32 or predicted.device != device:  # (fp32 as a rule)
                        predicted = predicted.to(device=device, dtype=torch.float32)
                    if step_only_numbers:
                        next_values = predicted  # (batch,)
                    else:
                        is_number = next_tokens == number_token_id  # (batch,)
                        next_values = torch.where(is_number, predicted, nan_column)  # (batch,)
                new_columns.append(next_values)

                if streamer is not None:
                    if streams_numbers:
                        streamer.put(next_tokens.cpu(), number_values=next_values.cpu())
                    else:
                        streamer.put(next_tokens.cpu())
                # Drop the references so the prefill's large logits are freed before the next step.
                del outputs
                sink[0] = step_hidden = None
        finally:
            _LAST_HIDDEN_STATE_SINK.reset(sink_token)

        if streamer is not None:
            streamer.end()

        if not return_dict_in_generate:
            if uses_head and bool((input_ids[:, prompt_length:] == number_token_id).any()):
                # The stock `text-generation` pipeline, for one, asks for the ids only.
                logger.warning_once(
                    f"{type(self).__name__}.generate generated <number_token>, whose values (the number head's) "
                    "are dropped when it returns only the ids; pass return_dict_in_generate=True (its "
                    "`number_values` go to `processor.decode(ids, number_values)`) or use the `drivecode` pipeline."
                )
            return input_ids
        return DriveCodeGenerateOutput(
            sequences=input_ids,
            number_values=_with_columns(number_values, new_columns),
            scores=scores,
            logits=raw_logits,
            attentions=attentions,
            hidden_states=hidden_states,
            cache=model_kwargs.get("cache"),
        )

    def _direct_decode_step(
        self,
        model_inputs: dict,
        number_column: torch.Tensor | None,
        projector_alone: bool,
        output_hidden_states: bool,
        lm_forward,
        embed_words,
        embeddings_dtype: torch.dtype | None,
        project_numbers,
    ):
        """A cached decode step on the wrapped LM itself (`lm_forward`: its call, or its compiled call), on the inputs
        its own `prepare_inputs_for_generation` made: what `forward` computes with `output_number_predictions=False`,
        returned as the LM's own output, with the last hidden state when `output_hidden_states`. `number_column`
        `(batch,)`: the values the step feeds (NaN in word rows). A step that feeds no number (`None`) needs only the
        word embedding (`embed_words`: the input embeddings, or `_word_embedding_function`'s), and one whose every
        row feeds a number in projector mode (`projector_alone`: the projector's output in `embeddings_dtype`, the
        word embeddings') only the projector's, run on the column itself (2-D, so the linears need no reshapes);
        any other step embeds the words and places the numbers as `embed_inputs` does (`_place_numbers`). The projector is `project_numbers` (see `_decode_number_path`): what `embed_inputs` would
        return, up to the last bit."""
        input_ids = model_inputs.pop("input_ids")
        if number_column is None:
            inputs_embeds = embed_words(input_ids)  # (batch, 1, d)
        elif projector_alone:
            number_embeds = project_numbers(number_column, embeddings_dtype)  # (batch, d)
            inputs_embeds = number_embeds.unsqueeze(1)  # (batch, 1, d)
        else:
            inputs_embeds = self._place_numbers(
                embed_words(input_ids),
                self.get_number_mask(input_ids),
                number_column[:, None],
                project_numbers,
            )
        model_inputs["inputs_embeds"] = inputs_embeds
        if output_hidden_states:
            # the head's input, and no other layer's
            model_inputs["output_hidden_states"] = last_hidden_state_request(self.config.text_config)
        return lm_forward(**model_inputs, return_dict=True)

    def _generation_number_values(
        self,
        input_ids: torch.LongTensor,
        number_values: torch.Tensor | None,
        inputs_embeds: torch.Tensor | None,
    ) -> torch.Tensor:
        """The prompt's `number_values` checked against what `generate` was given, as fp32 on the ids' device.

        `generate`'s own wording for the two mistakes the forward cannot name: values with `inputs_embeds` only
        (no ids to place them on), and number tokens without values.
        """
        config = self.config
        if number_values is not None and not isinstance(number_values, torch.Tensor):
            raise TypeError(
                "DriveCodeForCausalLM.generate: number_values must be a torch.Tensor shaped like input_ids (the "
                f"processor returns one with return_tensors='pt'), got {type(number_values).__name__}."
            )
        if number_values is not None and inputs_embeds is not None and input_ids.shape[1] == 0:
            raise ValueError(
                f"DriveCodeForCausalLM.generate: number_values {tuple(number_values.shape)} was passed with "
                f"inputs_embeds {tuple(inputs_embeds.shape)} and no input_ids, so the <number_token> positions are "
                "unknown. Pass input_ids with number_values (the model embeds the numbers), or embed them yourself "
                "with `model.embed_inputs(input_ids, number_values)` and pass only inputs_embeds."
            )
        if number_values is None:
            is_number = input_ids == config.number_token_id  # (batch, seq)
            if config.number_embedding != "token" and inputs_embeds is None and is_number.any():
                row, pos = (int(i) for i in is_number.nonzero()[0])
                raise ValueError(
                    f"DriveCodeForCausalLM.generate: input_ids hold <number_token> (id {config.number_token_id}) at "
                    f"row {row}, position {pos} ({int(is_number.sum())} in total), but no number_values were passed; "
                    f"number_mode={config.number_mode!r} embeds each number's value. Pass number_values shaped like "
                    "input_ids (the processor returns it), NaN at the other positions."
                )
            return torch.full(input_ids.shape, float("nan"), dtype=torch.float32, device=input_ids.device)
        if number_values.shape != input_ids.shape:
            raise ValueError(
                f"DriveCodeForCausalLM.generate: number_values must be shaped like input_ids, got number_values "
                f"{tuple(number_values.shape)} and input_ids {tuple(input_ids.shape)}."
            )
        return number_values.to(device=input_ids.device, dtype=torch.float32)


def _sentence_start(text: str) -> int:
    """Where the last sentence of `text` starts: after its last ". " (or newline), else 0."""
    return max(text.rfind(". ") + 2 if ". " in text else 0, text.rfind("\n") + 1)


class DriveCodeTextStreamer(BaseStreamer):
    r"""
    Prints the generated text as it is produced, with each `<number_token>` written as its value.

    Like [`~generation.TextStreamer`], but decodes through the DriveCode processor, so that numbers appear as
    text. A number's text is set by the rest of its sentence (its unit, the pair it closes), so a sentence that
    holds one is printed when it ends (". " or a newline); the stream always adds up to the final decode. Batch
    size 1.

    Args:
        processor (`DriveCodeProcessor`):
            Anything with `decode(token_ids, number_values=..., **decode_kwargs) -> str`.
        skip_prompt (`bool`, *optional*, defaults to `False`):
            Whether to leave the prompt out of the stream.
        context (`str`, *optional*, defaults to `""`):
            As in `processor.decode`: the text before the generated tokens in the same message (an assistant
            prefill that `generate` continues), read for the first numbers' kinds and labels and not printed. The
            `drivecode` pipeline sets it from the continued message (`set_context`).
        decode_kwargs (`dict`, *optional*):
            Passed to `processor.decode` (e.g. `skip_special_tokens=True`).

    Example:

    ```python
    >>> streamer = DriveCodeTextStreamer(processor, skip_prompt=True, skip_special_tokens=True)
    >>> model.generate(**inputs, streamer=streamer, max_new_tokens=40)
    ```

    Subclass and override `on_finalized_text` to send the text elsewhere (a queue, a socket).
    """

    accepts_number_values = True
    # How much of the text already printed the next numbers are decoded after (`_keep_context`).
    context_chars = 2000

    def __init__(self, processor, skip_prompt: bool = False, context: str = "", **decode_kwargs: Any):
        self.processor = processor
        self.skip_prompt = skip_prompt
        self.context = context
        self.decode_kwargs = decode_kwargs
        self._prompt_number_values: torch.Tensor | None = None
        self._reset()

    def _reset(self) -> None:
        self.token_cache: list[int] = []
        self.value_cache: list[float] = []
        self.print_len = 0
        self.next_tokens_are_prompt = True
        self._context = self.context

    def set_prompt_number_values(self, number_values: torch.Tensor | None) -> None:
        """Called by `generate` before the prompt is put: the prompt's `number_values` (or `None`)."""
        self._prompt_number_values = number_values

    def set_context(self, context: str) -> None:
        """`context` for the coming stream only (the constructor's comes back at its end)."""
        self._context = context

    def _decode(self, token_ids: list[int], values: list[float]) -> str:
        # `context` only when there is one (a processor without the argument streams as before).
        context = {"context": self._context} if self._context else {}
        return self.processor.decode(token_ids, number_values=values, **context, **self.decode_kwargs)

    def _keep_context(self, text: str) -> None:
        """Adds flushed `text` (numbers as placeholders, as the final decode scans them) to what the next numbers
        are read after, so that a keyword before a line break still labels the number after it ("Speed:\n12.5"),
        as in the decode of the whole text; the last `context_chars` characters, from a line start when one is
        among them."""
        context = self._context + text
        if len(context) > self.context_chars:
            context = context[-self.context_chars :]
            context = context[context.find("\n") + 1 :]
        self._context = context

    def put(self, value: torch.Tensor, number_values: torch.Tensor | None = None) -> None:
        """Receives token ids (and their values, NaN at non-number tokens), prints what is final."""
        if value.dim() > 1:
            if value.shape[0] > 1:
                raise ValueError("DriveCodeTextStreamer only supports batch size 1.")
            value = value[0]
        if number_values is None:
            prompt_values = self._prompt_number_values if self.next_tokens_are_prompt else None
            if prompt_values is not None and prompt_values.shape[-1] == value.shape[-1]:
                number_values = prompt_values.reshape(-1).cpu()
            else:
                number_values = torch.full(value.shape, float("nan"))
        elif number_values.dim() > 1:
            number_values = number_values[0]
        if self.skip_prompt and self.next_tokens_are_prompt:
            self.next_tokens_are_prompt = False
            return
        self.next_tokens_are_prompt = False

        self.token_cache.extend(value.tolist())
        self.value_cache.extend(number_values.float().tolist())
        text = self._decode(self.token_cache, self.value_cache)
        # (without a `<number_token>` among the tokens, the placeholder text is `text` itself)
        number_id = getattr(self.processor, "number_token_id", None)
        placeholders = (
            self.processor.decode(
                self.token_cache, number_values=[math.nan] * len(self.token_cache), **self.decode_kwargs
            )
            if number_id in self.token_cache
            else text
        )
        if text.endswith("\n"):
            printable_text = text[self.print_len :]
            self._keep_context(placeholders)
            self.token_cache, self.value_cache = [], []
            self.print_len = 0
        else:
            # Hold back everything after the last space: the next token may still change that word. A number's
            # text is set by what follows it in its sentence too (its unit, the pair it closes, its precision):
            # while the last sentence holds one, hold back to that sentence's start.
            end = text.rfind(" ") + 1
            if (
                getattr(self.processor, "number_token", "<number_token>")
                in placeholders[_sentence_start(placeholders) :]
            ):
                end = _sentence_start(text)
            printable_text = text[self.print_len : max(end, self.print_len)]
            self.print_len += len(printable_text)
        self.on_finalized_text(printable_text)

    def end(self) -> None:
        """Flushes what is left and ends the stream."""
        printable_text = ""
        if self.token_cache:
            printable_text = self._decode(self.token_cache, self.value_cache)[self.print_len :]
        self._reset()
        self._prompt_number_values = None
        self.on_finalized_text(printable_text, stream_end=True)

    def on_finalized_text(self, text: str, stream_end: bool = False) -> None:
        """Prints the new text to stdout, and a newline at the end of the stream."""
        print(text, flush=True, end="" if not stream_end else None)
