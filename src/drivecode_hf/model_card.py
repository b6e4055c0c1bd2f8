"""Model cards for saved checkpoints, built with `huggingface_hub`'s `ModelCard`, `ModelCardData` and `EvalResult`.

The metadata (library, pipeline tag, license, `base_model`, `datasets`, `model-index` results) comes from
`ModelCardData`, so the YAML is what the Hub expects: `base_model` and `datasets` hold Hub repo ids or are
left out (a model trained from scratch has no `base_model`), and a metric that could not be measured (no answer
parsed) is left out of `model-index` rather than written as `null`. The prose is `model_cards/drivecode_template.md`
filled with `string.Template`; what it says of the training data follows the rows' `scenario` (highway-env
simulation, or a loaded real-world set such as BDD-X). `drivecode demo` and `drivecode train` both write `README.md` through here.
"""

from __future__ import annotations

import json
import re
from collections.abc import Mapping, Sequence
from importlib import resources
from pathlib import Path
from string import Template
from typing import Any

from .atomic_file import write_text_atomic
from .data.highway import SCENARIOS, state_prompt
from .evaluation.report import finite_number, metric_with_ci
from .models.drivecode.configuration_drivecode import NUMBER_MODES

TRANSFORMERS_FLOOR = "5.27.1"
SMOLLM2_REPO_ID = "HuggingFaceTB/SmolLM2-135M-Instruct"
# (metric key, model-index metric type, human name); the paper's control-signal and trajectory metrics.
CARD_METRICS = (
    ("speed_rmse", "rmse", "speed RMSE (m/s)"),
    ("steer_rmse", "rmse", "steering RMSE (deg)"),
    ("waypoint_l2", "l2", "mean waypoint L2 (m)"),
)
_TAGS = ["drivecode", "autonomous-driving", "number-encoding", "custom_code"]
# The `scenario` of the public sets' rows (`drivecode_hf.data.loaders`): real-world data, not the simulator's.
_REAL_WORLD_DATA = {
    "bddx": "DriveGPT4's BDD-X labels (real dash-cam video of human driving)",
    "omnidrive": "OmniDrive path data (nuScenes, real sensor data)",
}
_SIMULATOR_LIMITS = (
    "This model was trained on a simulator with simple vehicle dynamics and rule-based\n"
    "traffic. It has never seen real sensor data, it is small, and its numbers can be wrong by large margins."
)


# How an arm's numbers enter the model (`NumberMode.embedding`), and what a generated number feeds back.
_NUMBERS_IN = {
    "projector": "every driving-relevant number of a prompt is one `<number_token>` whose value is embedded by a "
    "**number projector**",
    "xval": "every driving-relevant number of a prompt is one `<number_token>` whose embedding is scaled by its "
    "value (xVal)",
    "token": "the numbers of a prompt stay text tokens",
}
_FED_BACK = {
    "projector": "it is fed back through the projector",
    "xval": "it scales the next step's `<number_token>` embedding",
    "token": "the next step reads the plain `<number_token>` embedding (the value is not fed back)",
}


def arm_description(number_mode: str) -> str:
    """What the card says of the arm's number path (`NUMBER_MODES`): how numbers enter and leave the model."""
    mode = NUMBER_MODES[number_mode]
    numbers_in = _NUMBERS_IN[mode.embedding]
    numbers_in = numbers_in[0].upper() + numbers_in[1:]
    if not mode.numbers_out:
        unused = " (DriveGPT4 style; no number projector or head)" if mode.embedding == "token" else ""
        return f"{numbers_in}, and the answer writes its numbers as text{unused}."
    return (
        f"{numbers_in}, and a **number head** regresses numbers from the same hidden states as the LM head. When the "
        f"LM head emits `<number_token>` during generation, the head's value is the number, and "
        f"{_FED_BACK[mode.embedding]}."
    )


def training_data(scenarios: Sequence[str], n_train: int) -> tuple[str, str, bool]:
    """`(sentence, limits, simulated)`: what the card says of the training data (its rows' `scenario` values), the
    sentence of the "Intended use and limits" section about it, and whether every row is highway-env's."""
    simulated = [s for s in scenarios if s in SCENARIOS]
    others = [s for s in scenarios if s not in SCENARIOS]
    sources = [f"rule-based (IDM/MOBIL) driving in highway-env ({', '.join(simulated)})"] if simulated else []
    # ("unknown": `drivecode train` on rows without a `scenario` column.)
    sources += [
        _REAL_WORLD_DATA.get(s, "driving data of unknown origin" if s == "unknown" else f"`{s}` driving data")
        for s in others
    ]
    if not others:
        return f"Trained on {n_train} samples of {sources[0]}, split by episode.", _SIMULATOR_LIMITS, True
    data = " and ".join(sources)
    limits = f"This model was trained on {data} only, and its numbers can be wrong by large margins."
    return f"Trained on {n_train} samples of {data}.", limits, False


def results_table(arms: Mapping[str, Mapping]) -> str:
    """A markdown table of each arm's speed / steering RMSE, waypoint L2 (with CIs when present), parse failures."""
    rows = [
        "| arm | speed RMSE (m/s) | steer RMSE (deg) | waypoint L2 (m) | parse failures |",
        "|---|---|---|---|---|",
    ]
    for arm, m in arms.items():
        cells = " | ".join(
            metric_with_ci(m, key, over_seeds=False, numbers_only=True) for key, _, _ in CARD_METRICS
        )
        rows.append(f"| {arm} | {cells} | {_count(m.get('parse_failures'))} |")
    return "\n".join(rows)


def _count(value: Any) -> str:
    """A failure count: a whole number as it is, a mean over seeds to one decimal (as results.md writes it)."""
    number = finite_number(value)
    if number is None:
        return "n/a"
    return f"{number:.0f}" if number == round(number) else f"{number:.1f}"


def hub_base_model(base: str | None) -> str | None:
    """The Hub repo id to declare as `base_model`, or None (trained from scratch, or a local folder with no id).

    Accepts what `drivecode train --base` takes: `scratch`, `smollm2`, a Hub id, or a local model folder (whose
    `config.json` `_name_or_path` is used when it is a valid repo id and names no local folder, see
    `_names_a_local_folder`).
    """
    from huggingface_hub.utils import HFValidationError, validate_repo_id

    if base in (None, "", "scratch"):
        return None
    if base == "smollm2":
        return SMOLLM2_REPO_ID
    candidate: Any = base
    folder = Path(base).expanduser()
    snapshot = _hub_cache_repo_id(folder)
    if snapshot is not None:
        candidate = snapshot
    elif folder.exists():
        try:
            candidate = json.loads((folder / "config.json").read_text()).get("_name_or_path")
        except (OSError, ValueError):
            return None
        if isinstance(candidate, str) and _names_a_local_folder(candidate, folder):
            return None
    if not isinstance(candidate, str) or not candidate or Path(candidate).expanduser().exists():
        return None
    try:
        validate_repo_id(candidate)
    except HFValidationError:
        return None
    return candidate


# The folders `transformers.Trainer` writes: a checkpoint (`checkpoint-<step>`) and its default output folder.
_TRAINER_FOLDER_RE = re.compile(r"checkpoint-\d+|tmp_trainer")


def _names_a_local_folder(name_or_path: str, folder: Path) -> bool:
    """Whether the `_name_or_path` of the local model folder `folder` names a local folder, not a Hub repo id that
    `validate_repo_id` would pass. transformers 4.x saved the path `from_pretrained` was given, a relative one as
    given: a Trainer folder ("checkpoint-500", "out/checkpoint-500", "tmp_trainer"), or a folder that holds `folder`
    ("out" or "runs/exp1" for `.../runs/exp1/checkpoint-500`). The card had declared them as `base_model`. A folder
    named as its own `_name_or_path` ("models/meta-llama/Llama-2-7b-hf") is a copy of that repo: its id stands."""
    parts = [part for part in re.split(r"[\\/]", name_or_path) if part not in ("", ".")]
    if any(_TRAINER_FOLDER_RE.fullmatch(part) for part in parts):
        return True
    ancestors = folder.resolve().parents
    return bool(parts) and any(tuple(parts) == ancestor.parts[-len(parts) :] for ancestor in ancestors)


def _hub_cache_repo_id(folder: Path) -> str | None:
    """`owner/name` of a Hub cache snapshot folder (`.../models--owner--name/snapshots/<revision>`), else None."""
    parts = folder.resolve().parts if folder.exists() else folder.parts
    if len(parts) >= 3 and parts[-2] == "snapshots" and parts[-3].startswith("models--"):
        return parts[-3].removeprefix("models--").replace("--", "/")
    return None


def local_base_description(base: str | None) -> str | None:
    """How the card names a `--base` that is a local folder without a Hub id (`hub_base_model` gives None): its
    architecture (config.json) and the folder's own name (not its path, which is the user's machine's), or None
    for a from-scratch model, SmolLM2, a Hub id or a folder with no config."""
    if base in (None, "", "scratch", "smollm2"):
        return None
    folder = Path(base).expanduser()
    try:
        config = json.loads((folder / "config.json").read_text())
    except (OSError, ValueError):
        return None
    architectures = config.get("architectures") if isinstance(config, dict) else None
    kind = architectures[0] if isinstance(architectures, list) and architectures else config.get("model_type")
    what = f"`{kind}` checkpoint" if isinstance(kind, str) and kind else "checkpoint"
    return f"a local {what} (folder `{folder.resolve().name}`; no Hub id in its config)"


def base_license(base: str | None) -> str | None:
    """The license to declare for a model trained from `base` (as `drivecode train --base` takes it).

    `apache-2.0` for a from-scratch model (this project's) and SmolLM2 (its own); the README.md front matter
    `license` of a local folder (or Hub cache snapshot), or of a Hub id's repo (`_base_readme`), when it has one;
    else None, and the card declares none: the weights carry the base model's license, which could not be read, so
    the user must state it.
    """
    if base in (None, "", "scratch", "smollm2"):
        return "apache-2.0"
    license_ = _base_card_data(base).get("license")
    return license_ if isinstance(license_, str) and license_ else None


def _base_readme(base: str) -> Path | None:
    """The README.md of `base`: a local folder's, or, for a Hub id that names no local folder, the repo's from the Hub
    cache (downloaded where it is not cached and the Hub is reachable; `from_pretrained` fetches only the model's
    files). None where there is none."""
    folder = Path(base).expanduser()
    if folder.exists():
        readme = folder / "README.md"
        return readme if readme.is_file() else None
    from huggingface_hub import hf_hub_download
    from huggingface_hub.utils import HFValidationError, validate_repo_id

    try:
        validate_repo_id(base)
    except HFValidationError:
        return None
    try:
        return Path(hf_hub_download(base, "README.md"))
    except (
        Exception
    ):  # (offline and not cached, no such file, no access: no license read, as without a README)
        return None


def _base_card_data(base: str) -> dict:
    """The front matter of `base`'s README.md (`_base_readme`), `{}` where there is none or it cannot be read."""
    readme = _base_readme(base)
    if readme is None:
        return {}
    try:
        from huggingface_hub import ModelCard

        data = ModelCard.load(readme).data.to_dict()
    except Exception:  # an unreadable card is no license, not a failed training run
        return {}
    return data if isinstance(data, dict) else {}


def base_license_terms(base: str | None) -> dict[str, str]:
    """`license_name` and `license_link` for the card of a model trained from a `base` whose license is `other`: the
    base's README names its license there (as the Hub asks for `other`); `{}` for any other license or none. A
    relative link (a file of the base's repo, e.g. `LICENSE`) becomes that file's Hub URL when the base has a Hub id
    (`hub_base_model`), else it is left out: the checkpoint has no such file."""
    if base_license(base) != "other":
        return {}
    data = _base_card_data(base)
    terms = {}
    if isinstance(data.get("license_name"), str) and data["license_name"]:
        terms["license_name"] = data["license_name"]
    link = data.get("license_link")
    if isinstance(link, str) and link:
        if re.match(r"https?://", link):
            terms["license_link"] = link
        elif (hub_id := hub_base_model(base)) is not None:
            terms["license_link"] = f"https://huggingface.co/{hub_id}/blob/main/{link.removeprefix('./')}"
    return terms


# A prompt of the highway data, written by its own `state_prompt`, for a card built without one of the model's.
EXAMPLE_PROMPT = state_prompt(
    {
        "leader": {"gap": 30.0, "rel_speed": -2.0},
        "lane": 2,
        "lanes": 3,
        "speed_limit": 30.0,
        "offset": 0.0,
        "heading": 0.0,
        "speeds": [24.1, 24.0, 23.9, 23.8],
        "accel": -0.2,
        "n_vehicles": 1,
        "vehicles": [{"relation": "same lane", "x": 30.0, "y": 0.0, "rel_speed": -2.0}],
    }
)


IMAGE_PLACEHOLDER = "<image>"  # (a frame's place in a LLaVA-format prompt, as the VLM processor reads it)
_CHAT_NOTE = "# Chat messages, so that the prompt gets the chat template the model was trained with."


def _example_call(images: int) -> dict[str, str]:
    """The imports and the pipeline call of the card's example: a chat of the prompt alone, or, for a VLM whose
    prompt places `images` frames (it was trained on them), the chat with one image per `<image>`."""
    if not images:
        return {
            "example_imports": "from transformers import pipeline",
            "example_call": f'{_CHAT_NOTE}\nout = driver([{{"role": "user", "content": prompt}}])',
        }
    frames = (
        '[Image.open("frame.png")]'
        if images == 1
        else f'[Image.open(f"frame_{{i}}.png") for i in range({images})]'
    )
    return {
        "example_imports": "from PIL import Image\nfrom transformers import pipeline",
        "example_call": (
            f"# One camera frame per `<image>` of the prompt, like those it was trained on (your files).\n"
            f"images = {frames}\n{_CHAT_NOTE}\n"
            'out = driver({"text": [{"role": "user", "content": prompt}], "images": images})'
        ),
    }


def _python_string(text: str, indent: int, width: int = 88) -> str:
    """`text` as adjacent Python string literals, one per line of at most ~`width` characters, indented; they join
    to `text` exactly (split after a run of spaces only: a leading space, or a run of them at a break, was lost)."""
    pieces, line = [], ""
    for chunk in re.split(r"(?<= )(?=[^ ])", text):  # (each a word and the spaces after it)
        if line and len(json.dumps((line + chunk).rstrip(" ") + " ", ensure_ascii=False)) + indent > width:
            pieces.append(line)
            line = chunk
        else:
            line += chunk
    pieces.append(line)
    return "\n".join(" " * indent + json.dumps(piece, ensure_ascii=False) for piece in pieces)


def build_model_card(
    *,
    number_mode: str,
    metrics: Mapping[str, Any] | None,
    results_section: str,
    training: str,
    parameters: int,
    n_train: int,
    scenarios: Sequence[str],
    base_model: str | None = None,
    dataset_id: str | None = None,
    model_name: str | None = None,
    example_prompt: str | None = None,
    license: str | None = "apache-2.0",
    license_terms: Mapping[str, str] | None = None,
    base_description: str | None = None,
    vision: bool = False,
):
    """A `huggingface_hub.ModelCard` for one arm's checkpoint.

    Args:
        number_mode (`str`): the arm (`DriveCodeConfig.number_mode`).
        metrics (`Mapping`, *optional*): the arm's held-out metrics (`speed_rmse`, `steer_rmse`, `waypoint_l2`,
            ...); finite ones go into `model-index`.
        results_section (`str`): the markdown under "Results on the held-out episodes".
        training (`str`): how it was trained, one paragraph.
        parameters (`int`), n_train (`int`), scenarios (`Sequence[str]`): shown in the card; the scenarios (the
            rows' `scenario` values) also say what data it was (see `training_data`).
        base_model (`str`, *optional*): a Hub repo id (see `hub_base_model`); None for a from-scratch model.
        dataset_id (`str`, *optional*): the Hub id of the training data (e.g. after `push_to_hub`), declared in
            `datasets` and as the `model-index` dataset; without it the dataset is described, not linked.
        model_name (`str`, *optional*, defaults to `drivecode-highway-<number_mode>`, or `drivecode-<number_mode>`
            for data that is not only highway-env's).
        example_prompt (`str`, *optional*, defaults to `EXAMPLE_PROMPT`): the prompt of the card's pipeline
            example; give one of the model's own held-out prompts, so that the example asks what it was trained on.
            For a VLM (`vision`) trained on frames, with its `<image>` placeholders: the example then passes one
            image per placeholder.
        license (`str`, *optional*, defaults to `"apache-2.0"`): the card's `license`; a fine-tune carries its
            base model's (see `base_license`); None declares none.
        license_terms (`Mapping`, *optional*): `license_name` / `license_link` beside a `license` of `other` (see
            `base_license_terms`).
        base_description (`str`, *optional*): the base when it has no Hub id (`local_base_description`); without
            it and `base_model`, the card says the model was trained from scratch.
        vision (`bool`, *optional*, defaults to `False`): a vision-language model (a wrapped VLM): the card's
            `pipeline_tag` is `image-text-to-text` and its text says so.
    """
    from huggingface_hub import EvalResult, ModelCard, ModelCardData
    from huggingface_hub.utils import validate_repo_id

    for repo_id in (base_model, dataset_id):
        if repo_id is not None:
            validate_repo_id(repo_id)  # raises HFValidationError naming the bad id
    data_sentence, data_limits, simulated = training_data(scenarios, n_train)
    model_name = model_name or (
        f"drivecode-highway-{number_mode}" if simulated else f"drivecode-{number_mode}"
    )
    eval_results = []
    for key, metric_type, name in CARD_METRICS:
        value = finite_number((metrics or {}).get(key))
        if value is None:
            continue
        eval_results.append(
            EvalResult(
                task_type="image-text-to-text" if vision else "text-generation",  # (as the pipeline_tag)
                task_name="Driving control and trajectory prediction",
                dataset_type=dataset_id or ("highway-env" if simulated else "-".join(scenarios)),
                dataset_name=dataset_id
                or (
                    "highway-env rule-based driving (drivecode data), held-out episodes"
                    if simulated
                    else f"{', '.join(scenarios)} driving data, test split"
                ),
                dataset_split="test",
                metric_type=metric_type,
                metric_name=name,
                metric_value=round(value, 4),
            )
        )
    data = ModelCardData(
        library_name="transformers",
        pipeline_tag="image-text-to-text" if vision else "text-generation",
        license=license,
        **dict(license_terms or {}),
        language="en",
        base_model=base_model,
        datasets=[dataset_id] if dataset_id else None,
        tags=[*_TAGS, "highway-env"] if simulated else list(_TAGS),
        metrics=sorted({metric_type for _, metric_type, _ in CARD_METRICS}),
        model_name=model_name,
        eval_results=eval_results or None,
    )
    template = Template(resources.files("drivecode_hf").joinpath("templates/model_card.md").read_text())
    body = template.substitute(
        model_name=model_name,
        number_mode=number_mode,
        number_path=arm_description(number_mode),
        # (the text arms' numbers are decoded text, not the head's regression)
        outputs="Outputs are text plus regressed numbers"
        if NUMBER_MODES[number_mode].numbers_out
        else "Outputs are text, numbers included",
        parameters=f"{parameters:,}",
        base_description=f"[{base_model}](https://huggingface.co/{base_model})"
        if base_model
        else base_description or "none (trained from scratch)",
        model_kind="a vision-language model (its vision tower, projector and LM)"
        if vision
        else "a decoder LM",
        training_data=data_sentence,
        data_limits=data_limits,
        transformers_floor=TRANSFORMERS_FLOOR,
        results_section=results_section,
        training=training,
        example_prompt=_python_string(example_prompt or EXAMPLE_PROMPT, indent=4),
        **_example_call((example_prompt or "").count(IMAGE_PLACEHOLDER) if vision else 0),
    )
    return ModelCard(f"---\n{data.to_yaml()}\n---\n\n{body}")


def render_model_card(results: dict, number_mode: str = "drivecode", base_model: str | None = None) -> str:
    """The card of `drivecode demo`'s checkpoint, from the dict it writes to results.json.

    The checkpoint is training seed 0's run: with several seeds (`per_seed`), the card's figures (`model-index`
    and the table of every arm) are seed 0's, as measured on this very model; `results["arms"]` holds the means
    over the seeds, which the card had given as this model's."""
    per_seed = results.get("per_seed")
    arms = {arm: runs[0] for arm, runs in per_seed.items()} if per_seed else results["arms"]
    m = arms.get(number_mode, {})
    train = results["settings"]["train"]
    size = results["settings"]["size"]
    training = (
        f"Llama (hidden {size['hidden_size']}, {size['num_hidden_layers']} layers) with a byte-level BPE tokenizer "
        f"trained on the corpus (digits split one per token); AdamW, lr {train['learning_rate']}, cosine schedule, "
        f"warmup {train['warmup_ratio']:.0%}, {train['max_steps']} steps of batch {train['batch_size']}, seed "
        f"{train['seed']}. Every arm of the comparison used the same data, initialisation and optimiser."
    )
    seeds = (
        f"; training seed 0 of {len(next(iter(per_seed.values())))}, this checkpoint's, where `results.md` gives "
        "the means over the seeds"
        if per_seed
        else ""
    )
    section = (
        f"Measured by `drivecode demo` (bootstrap 95 % CIs in brackets; {results['data']['n_eval']} test samples; "
        f"n/a: no answer parsed{seeds}):\n\n" + results_table(arms)
    )
    card = build_model_card(
        number_mode=number_mode,
        metrics=m,
        results_section=section,
        training=training,
        parameters=int(results.get("parameters", 0)),
        n_train=results["data"]["n_train"],
        scenarios=results["data"]["scenarios"],
        base_model=base_model,
        example_prompt=results.get("example_prompt"),
    )
    return str(card)


def write_model_card(
    folder: str | Path, results: dict, number_mode: str = "drivecode", base_model: str | None = None
) -> Path:
    """Writes `README.md` (the Hub model card) of `drivecode demo` into a saved checkpoint folder."""
    path = Path(folder) / "README.md"
    write_text_atomic(path, render_model_card(results, number_mode=number_mode, base_model=base_model))
    return path


__all__ = [
    "CARD_METRICS",
    "EXAMPLE_PROMPT",
    "TRANSFORMERS_FLOOR",
    "arm_description",
    "base_license",
    "base_license_terms",
    "build_model_card",
    "hub_base_model",
    "render_model_card",
    "results_table",
    "training_data",
    "write_model_card",
]
