"""`NumberTextConfig.normalization_transforms`: an asinh of the robust z-score for heavy-tailed groups."""

from __future__ import annotations

import math
import statistics

import pytest
from _helpers_processor import driving_tokenizer

from drivecode_hf import DriveCodeProcessor
from drivecode_hf.models.drivecode.number_text_drivecode import NumberScanner, NumberTextConfig
from drivecode_hf.training.experiment import build_processor

# Mostly small steering (about a median of 0.5), a few lane-change commands far in the tail.
STEERS = [0.5 + 0.1 * ((i % 9) - 4) for i in range(60)] + [12.0, -15.0, 20.0, -25.0]


def _texts() -> list[str]:
    return [
        f"Speed: 20.0 m/s. Steering: {s:.2f} degrees. Heading {0.5 * (i % 5 - 2):.1f} degrees."
        for i, s in enumerate(STEERS)
    ]


def _fitted(transforms: dict[str, str]) -> NumberScanner:
    scanner = NumberScanner(NumberTextConfig(normalization="zscore", normalization_transforms=transforms))
    scanner.fit_normalization(_texts())
    return scanner


def _steer_span(scanner: NumberScanner, value: float = 0.3):
    (span,) = [sp for sp in scanner.scan(f"Steering: {value} degrees.") if sp.is_quantity]
    return span


def test_fit_stores_a_robust_scale_and_asinh_spreads_the_bulk():
    plain, asinh = _fitted({}), _fitted({"angle@steering": "asinh"})
    stats = asinh.config.normalization_stats["angle@steering"]
    values = [round(s, 2) for s in STEERS]
    assert stats["median"] == pytest.approx(statistics.median(values))
    mad = statistics.median(abs(v - stats["median"]) for v in values)
    assert stats["scale"] == pytest.approx(1.4826 * mad)
    assert stats["scale"] < stats["std"] / 4  # the tail inflates the std, not the robust scale
    span = _steer_span(asinh)
    assert asinh.stat_key(span) == "angle@steering"
    assert asinh.encode_value(0.3, span) == pytest.approx(
        math.asinh((0.3 - stats["median"]) / stats["scale"])
    )
    # A 0.3 degree command is several times further from 0 in model space than its plain z-score ...
    assert abs(asinh.encode_value(0.3, span) - asinh.encode_value(0.0, span)) > 3 * abs(
        plain.encode_value(0.3, span) - plain.encode_value(0.0, span)
    )
    # ... while a 25 degree one grows far less than the bulk does.
    assert abs(asinh.encode_value(-25.0, span)) < 1.5 * abs(plain.encode_value(-25.0, span))


def test_only_the_named_group_is_transformed():
    plain, asinh = _fitted({}), _fitted({"angle@steering": "asinh"})
    (heading,) = [sp for sp in asinh.scan("Heading 0.5 degrees.") if sp.is_quantity]
    assert asinh.stat_key(heading) == "angle@heading"
    assert asinh.encode_value(0.5, heading) == pytest.approx(plain.encode_value(0.5, heading))
    # The kind names every group of that kind.
    by_kind = _fitted({"angle": "asinh"})
    assert by_kind.encode_value(0.5, heading) != pytest.approx(plain.encode_value(0.5, heading))


@pytest.mark.parametrize("value", [0.0, 0.37, -3.5, 25.0, -40.0, 1234.5])
def test_round_trip(value):
    scanner = _fitted({"angle@steering": "asinh"})
    span = _steer_span(scanner)
    assert scanner.decode_value(scanner.encode_value(value, span), span) == pytest.approx(
        value, rel=1e-9, abs=1e-9
    )
    text = f"Speed: 20.5 m/s. Steering: {value:g} degrees."
    placeholder, values, _ = scanner.replace(text)
    assert scanner.fill(placeholder, values) == text


def test_an_out_of_range_model_value_names_itself():
    scanner = _fitted({"angle@steering": "asinh"})
    with pytest.raises(ValueError, match=r"1000\.0.*angle@steering.*float32"):
        scanner.decode_value(1000.0, _steer_span(scanner))


def test_bad_settings_are_refused():
    with pytest.raises(ValueError, match=r"'angle@steering'.*'log'"):
        NumberTextConfig(normalization="zscore", normalization_transforms={"angle@steering": "log"})
    with pytest.raises(ValueError, match=r"need normalization='zscore', got 'minmax'"):
        NumberTextConfig(normalization="minmax", normalization_transforms={"angle": "asinh"})
    bad = {"angle": {"mean": 0.0, "std": 1.0, "min": -1.0, "max": 1.0, "median": 0.0, "scale": 0.0}}
    with pytest.raises(ValueError, match=r"\['angle'\]\['scale'\] = 0.0 must be > 0"):
        NumberTextConfig(normalization="zscore", normalization_stats=bad)


def test_statistics_fitted_before_transforms_existed_are_refused_not_misread():
    old = {"angle": {"mean": 0.0, "std": 6.0, "min": -25.0, "max": 20.0, "count": 64}}
    scanner = NumberScanner(
        NumberTextConfig(
            normalization="zscore", normalization_stats=old, normalization_transforms={"angle": "asinh"}
        )
    )
    with pytest.raises(ValueError, match=r"'angle@steering'.*no median / scale.*fit_normalization"):
        scanner.encode_value(0.3, _steer_span(scanner))


def test_the_processor_saves_and_reloads_the_transform(tmp_path):
    samples = [
        {"conversations": [{"from": "human", "value": "Go."}, {"from": "gpt", "value": t}]} for t in _texts()
    ]
    processor = build_processor(
        driving_tokenizer(), "drivecode", samples, normalization_transforms={"angle@steering": "asinh"}
    )
    processor.save_pretrained(tmp_path)
    loaded = DriveCodeProcessor.from_pretrained(tmp_path)
    assert loaded.number_config["normalization_transforms"] == {"angle@steering": "asinh"}
    text = ["Steering: 0.3 degrees."]
    assert loaded(text=text)["number_values"] == processor(text=text)["number_values"]
    stats = loaded.number_config["normalization_stats"]["angle@steering"]
    (value,) = [v for v in loaded(text=text)["number_values"][0] if v == v]
    assert value == pytest.approx(math.asinh((0.3 - stats["median"]) / stats["scale"]), rel=1e-6)
    # The text arm writes numbers as text: it has no statistics and ignores the transform.
    text_arm = build_processor(
        driving_tokenizer(), "text", samples, normalization_transforms={"angle": "asinh"}
    )
    assert text_arm.number_config["normalization_transforms"] == {}


def test_the_main_jobs_default_puts_the_lateral_groups_through_asinh_and_an_empty_dict_turns_it_off():
    from drivecode_hf.demo import DemoSettings
    from drivecode_hf.training.experiment import DEFAULT_NORMALIZATION_TRANSFORMS

    assert DEFAULT_NORMALIZATION_TRANSFORMS == {
        "angle@steering": "asinh",
        "angle@heading": "asinh",
        "coordinate.y@waypoints": "asinh",
    }
    assert DemoSettings().normalization_transforms == DEFAULT_NORMALIZATION_TRANSFORMS
    samples = [
        {"conversations": [{"from": "human", "value": "Go."}, {"from": "gpt", "value": t}]} for t in _texts()
    ]
    default = build_processor(driving_tokenizer(), "drivecode", samples)
    assert default.number_config["normalization_transforms"] == DEFAULT_NORMALIZATION_TRANSFORMS
    plain = build_processor(driving_tokenizer(), "xval", samples, normalization_transforms={})
    assert plain.number_config["normalization_transforms"] == {}
    stats = plain.number_config["normalization_stats"]["angle@steering"]
    (value,) = [v for v in plain(text=["Steering: 0.3 degrees."])["number_values"][0] if v == v]
    assert value == pytest.approx((0.3 - stats["mean"]) / stats["std"], rel=1e-6)


def _driving_sample(i: int) -> dict:
    """A main-job-shaped prompt and answer whose lateral numbers are mostly small, with a lane change's tail."""
    offset, heading = 0.1 * (i % 7 - 3), 0.4 * (i % 5 - 2) + (15.0 if i % 16 == 0 else 0.0)
    y = 0.2 * (i % 3 - 1) + (8.0 if i % 16 == 0 else 0.0)
    prompt = (
        f"Lane 2 of 3, limit 30 m/s, offset {offset:.1f} m, heading {heading:.1f} degrees. "
        "Speed history: 20.00, 20.10 m/s. Predict speed, steering and waypoints."
    )
    answer = f"Speed: 20.2 m/s. Steering: {STEERS[i]:.2f} degrees. Waypoints: ({10 + i % 4}.0, {y:.2f}), (20.0, {y:.2f})."
    return {"conversations": [{"from": "human", "value": prompt}, {"from": "gpt", "value": answer}]}


@pytest.mark.parametrize("arm", ["drivecode", "xval"])
def test_the_main_jobs_default_squashes_steering_heading_and_waypoint_y_and_z_scores_the_rest(arm):
    processor = build_processor(driving_tokenizer(), arm, [_driving_sample(i) for i in range(len(STEERS))])
    stats = processor.number_config["normalization_stats"]
    batch = processor(
        text=["offset 0.3 m, heading 1.5 degrees. Steering: 0.7 degrees. Waypoints: (12.0, 0.45)."]
    )
    values = [v for v in batch["number_values"][0] if v == v]
    assert len(values) == 5, values

    def asinh(value, group):
        return math.asinh((value - stats[group]["median"]) / stats[group]["scale"])

    def zscore(value, group):
        return (value - stats[group]["mean"]) / stats[group]["std"]

    expected = [
        zscore(0.3, "distance@offset"),
        asinh(1.5, "angle@heading"),
        asinh(0.7, "angle@steering"),
        zscore(12.0, "coordinate.x@waypoints"),
        asinh(0.45, "coordinate.y@waypoints"),
    ]
    assert values == pytest.approx(expected, rel=1e-5)
    # The squashed groups are heavy-tailed: a plain z-score would have put these values elsewhere.
    assert abs(values[1] - zscore(1.5, "angle@heading")) > 0.1
    assert abs(values[4] - zscore(0.45, "coordinate.y@waypoints")) > 0.1


def test_an_out_of_range_head_value_leaves_its_number_unread_instead_of_failing_the_decode():
    """One runaway head output in an asinh group must not abort a whole evaluation: its number stays
    `<number_token>` (the field fails to parse), and a NaN is no number, as in the other groups."""
    config = NumberTextConfig(normalization="zscore", normalization_transforms={"angle@steering": "asinh"})
    processor = DriveCodeProcessor(tokenizer=driving_tokenizer(), number_config=config)
    processor.fit_normalization(
        [f"Speed: {20 + i % 7} m/s. Steering: {0.1 * (i % 5) - 0.2:.2f} degrees." for i in range(50)]
    )
    encoded = processor("Speed: 20 m/s. Steering: 0.10 degrees.", return_tensors="pt")
    ids, values = encoded["input_ids"][0], encoded["number_values"][0].clone()
    steer = [i for i, t in enumerate(ids.tolist()) if t == processor.number_token_id][1]
    values[steer] = 100.0  # sinh(100) x scale is beyond float32
    assert processor.decode(ids, number_values=values, skip_special_tokens=False).endswith(
        "Steering: <number_token> degrees."
    )
    values[steer] = float("nan")
    assert math.isnan(processor.postprocess_numbers(ids.tolist(), values.tolist())[1])
