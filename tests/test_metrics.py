"""The paper's metrics against hand-computed values."""

import math

import numpy as np
import pytest

from drivecode_hf.evaluation.answers import ParsedAnswer, format_answer, parse_answer
from drivecode_hf.evaluation.metrics import (
    accuracy_within,
    bootstrap_ci,
    bucket_by_magnitude,
    bucket_by_sign,
    evaluate_predictions,
    heading_deg,
    heading_error,
    mae,
    normalised_l2,
    paired_bootstrap,
    point_l2,
    rmse,
    text_metrics,
    tokenize,
)


def test_rmse_mae_accuracy_by_hand():
    e = [3.0, -4.0, 0.0, 0.05]
    assert rmse(e) == pytest.approx(math.sqrt((9 + 16 + 0 + 0.0025) / 4))
    assert mae(e) == pytest.approx((3 + 4 + 0 + 0.05) / 4)
    assert accuracy_within(e, 0.1) == 50.0  # 0.0 and 0.05
    assert accuracy_within(e, 3.0) == 75.0  # |e| <= delta is inclusive
    assert accuracy_within(e, 5.0) == 100.0
    assert math.isnan(rmse([])) and math.isnan(accuracy_within([], 1.0))


def test_accuracy_counts_an_error_of_exactly_delta_written_with_decimals():
    # 23.51 - 23.41 is 0.10000000000000142 in floats: an answer 0.1 off is within A_0.1, as the paper counts it.
    pred, gt = np.array([23.51, 7.3, 1.05, 12.0]), np.array([23.41, 7.2, 0.55, 17.0])
    assert accuracy_within(pred - gt, 0.1) == 50.0
    assert accuracy_within(pred - gt, 0.5) == 75.0 and accuracy_within(pred - gt, 5.0) == 100.0
    assert accuracy_within([0.1000001], 0.1) == 0.0


def test_heading_is_the_papers_formula_and_wraps():
    # theta = -deg(atan2(-y, x)): straight ahead 0, right (y > 0 in our frame) +90, left -90.
    np.testing.assert_allclose(heading_deg([[1, 0], [0, 1], [0, -1], [1, 1]]), [0, 90, -90, 45])
    # 179 deg vs -179 deg differ by 2 degrees across the wrap, not 358.
    p179 = [math.cos(math.radians(179)), math.sin(math.radians(179))]
    m179 = [math.cos(math.radians(-179)), math.sin(math.radians(-179))]
    assert heading_error([p179], [m179])[0] == pytest.approx(-2.0)
    assert heading_error([m179], [p179])[0] == pytest.approx(2.0)
    assert heading_error([[1, 0]], [[-1, 0.0]])[0] == pytest.approx(-180.0)  # range is [-180, 180)


def test_point_l2_and_normalised_l2():
    np.testing.assert_allclose(point_l2([[3, 4], [1, 1]], [[0, 0], [1, 1]]), [5.0, 0.0])
    # ||[3, 4]||_2 / N with N = 2 -> 2.5 (not the RMS 3.54).
    assert normalised_l2([3.0, -4.0]) == pytest.approx(2.5)
    with pytest.raises(ValueError, match="shapes"):
        point_l2([[1, 2]], [[1, 2, 3]])


def test_bootstrap_ci_contains_the_mean_and_is_deterministic():
    rng = np.random.default_rng(1)
    v = rng.normal(2.0, 1.0, size=200)
    lo, hi = bootstrap_ci(v, n=500, seed=3)
    assert lo < v.mean() < hi
    assert (lo, hi) == bootstrap_ci(v, n=500, seed=3)
    assert 0.1 < hi - lo < 0.5  # ~ 2 * 1.96 / sqrt(200) = 0.28
    lo_m, hi_m = bootstrap_ci(v, stat=np.median, n=200, seed=0)
    assert lo_m < np.median(v) < hi_m


def test_paired_bootstrap_sign():
    rng = np.random.default_rng(0)
    b = np.abs(rng.normal(1.0, 0.3, size=300))
    a = b * 0.5  # arm A halves every error
    res = paired_bootstrap(a, b, n=500)
    assert res["diff"] == pytest.approx(a.mean() - b.mean())
    assert res["diff"] < 0 and res["ci"][1] < 0
    assert res["p_a_not_better"] == 0.0 and res["p_two_sided"] == 0.0
    flipped = paired_bootstrap(b, a, n=500)
    assert flipped["diff"] > 0 and flipped["ci"][0] > 0 and flipped["p_a_not_better"] == 1.0
    with pytest.raises(ValueError, match="same samples"):
        paired_bootstrap(a, b[:-1])


def test_paired_bootstrap_keeps_only_pairs_finite_in_both_arms():
    """A NaN (an unanswered sample) in one arm had made the difference and CI NaN but p_two_sided 0.0, a
    'significant' difference of nothing."""
    res = paired_bootstrap([1.0, math.nan, 2.0], [0.5, 0.5, 0.5], n=200)
    assert res == paired_bootstrap([1.0, 2.0], [0.5, 0.5], n=200)
    assert res["n"] == 2 and res["diff"] == pytest.approx(1.0) and res["p_two_sided"] == 0.0
    for a, b in (([math.nan, 1.0], [1.0, math.nan]), ([], []), ([math.inf], [1.0])):
        res = paired_bootstrap(a, b, n=50)
        assert res["n"] == 0
        assert all(
            math.isnan(x) for x in (res["diff"], *res["ci"], res["p_a_not_better"], res["p_two_sided"])
        )


def test_bucket_by_magnitude_edges_and_rmses():
    # |gt| = 1..100: linear quantiles 34.0, 67.0, 95.05 -> [0, 34) 33, [34, 67) 33, [67, 95.05) 29, rest 5.
    gt = np.arange(1, 101, dtype=float)
    err = np.where(gt > 95.05, 10.0, 1.0)
    buckets = bucket_by_magnitude(gt, err, n_boot=100)
    assert [b["n"] for b in buckets] == [33, 33, 29, 5]
    assert buckets[1]["range"] == [34.0, 67.0]
    assert buckets[-1]["range"][1] == math.inf and buckets[-1]["rmse"] == 10.0
    assert buckets[0]["rmse"] == buckets[0]["mae"] == 1.0 and buckets[0]["ci"] == [1.0, 1.0]
    # Many exact zeros (BDD-X turning angles): equal edges merge, no empty bucket.
    zeros = bucket_by_magnitude(np.r_[np.zeros(70), np.arange(1, 31.0)], np.ones(100), n_boot=10)
    assert sum(b["n"] for b in zeros) == 100 and all(b["n"] > 0 for b in zeros)
    # q(1/3) = q(2/3) = 0 collapse onto the lower edge: [0, 25.05) and [25.05, inf), like the paper's angle rows.
    assert [b["n"] for b in zeros] == [95, 5] and zeros[0]["range"] == [0.0, pytest.approx(25.05)]


def test_magnitude_bucket_edges_are_the_test_sets_not_the_parsed_samples():
    """|gt| = 1..10, errors gt / 10; arm B fails to parse the gt-10 sample. The edges come from every target (the
    paper's "GT Value Range" is one column for every method): B's top bucket [9.55, inf) is empty. They had been
    B's own quantiles, [8.6, inf) holding the gt-9 sample with error 0.9 in place of the one B could not answer."""
    speeds = np.arange(1, 11.0)
    targets = [{"speed": float(v)} for v in speeds]
    arm_a = [ParsedAnswer(speed=1.1 * v, ok=True) for v in speeds]
    arm_b = [*arm_a[:-1], ParsedAnswer(failed_fields=["speed"], error="speed: missing")]
    top_a = evaluate_predictions(arm_a, targets, n_boot=10)["buckets"]["magnitude"]["speed"]
    top_b = evaluate_predictions(arm_b, targets, n_boot=10)["buckets"]["magnitude"]["speed"]
    assert [b["range"] for b in top_a] == [b["range"] for b in top_b]
    assert top_a[-1]["range"][0] == pytest.approx(9.55) and top_a[-1]["n"] == 1 and top_a[-1]["rmse"] == 1.0
    assert top_b[-1]["range"][0] == pytest.approx(9.55) and top_b[-1]["n"] == 0
    assert sum(b["n"] for b in top_b) == 9


def test_bucket_by_sign():
    gt = [-1.0, -0.05, 0.0, 0.05, 0.06, 2.0]
    err = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0]
    neg, zero, pos = bucket_by_sign(gt, err, n_boot=50)
    assert (neg["name"], neg["n"], neg["rmse"]) == ("negative", 1, 1.0)
    assert zero["n"] == 3 and zero["mae"] == 3.0  # [-0.05, 0.05] is closed
    assert zero["rmse"] == pytest.approx(math.sqrt((4 + 9 + 16) / 3))
    assert pos["n"] == 2 and pos["rmse"] == pytest.approx(math.sqrt((25 + 36) / 2)) and pos["mae"] == 5.5
    assert zero["ci"][0] <= zero["rmse"] <= zero["ci"][1]


@pytest.mark.parametrize("split", [bucket_by_magnitude, bucket_by_sign])
def test_buckets_recombine_to_the_overall_rmse_as_the_papers_tables_a3_a4_do(split):
    """The paper's Table A3 / A4 buckets recombine to Table I's RMSE, sqrt(sum n_b rmse_b^2 / N): a per-bucket RMSE
    does too, whichever way the samples are split; a per-bucket mean absolute error does not."""
    rng = np.random.default_rng(0)
    gt, err = rng.normal(0, 5, 300), rng.standard_t(3, 300)
    buckets = split(gt, np.abs(err), n_boot=20)
    n = sum(b["n"] for b in buckets)
    assert n == 300
    recombined = math.sqrt(sum(b["n"] * b["rmse"] ** 2 for b in buckets if b["n"]) / n)
    assert recombined == pytest.approx(rmse(err))


def _targets(speed, steer, accel, wps):
    return {
        "speed": speed,
        "steer": steer,
        "accel": accel,
        "waypoints": wps,
        "action": "The car keeps its lane.",
        "justification": "The road ahead is clear.",
    }


def test_evaluate_predictions_counts_failures_and_computes_by_hand():
    wps = [[float(k), 0.0] for k in range(1, 7)]
    gts = [_targets(10.0, 0.0, 0.0, wps), _targets(20.0, 1.0, 1.0, wps), _targets(5.0, 0.0, 0.0, wps)]
    pred0 = format_answer(_targets(11.0, 0.0, 0.0, [[x, 0.0] for x, _ in wps]))
    shifted = [[x, 1.0] for x, _ in wps]  # every point 1 m to the right
    pred1 = format_answer(_targets(18.0, 1.0, 1.0, shifted))
    pred2 = "Speed: I do not know."
    parsed = [parse_answer(t) for t in (pred0, pred1, pred2)]
    res = evaluate_predictions(parsed, gts, n_boot=100)
    assert res["n"] == 3 and res["n_evaluated"] == 2
    assert res["parse_failures"] == 1 and res["failed_indices"] == [2]
    assert "speed" in res["failure_reasons"][2]
    assert res["speed_mae"] == pytest.approx(1.5)
    assert res["speed_rmse"] == pytest.approx(math.sqrt((1 + 4) / 2))
    assert res["speed_acc_1"] == 50.0 and res["speed_acc_5"] == 100.0 and res["speed_acc_0.1"] == 0.0
    assert res["speed_norm_l2"] == pytest.approx(math.sqrt(5) / 2)
    assert res["steer_rmse"] == 0.0 and res["accel_rmse"] == 0.0
    assert res["waypoint_l2"] == pytest.approx(0.5)  # 0 m for sample 0, 1 m for sample 1
    heading1 = np.mean([math.degrees(math.atan2(1.0, k)) for k in range(1, 7)])
    assert res["heading_error"] == pytest.approx(heading1 / 2)
    assert res["waypoint_norm_l2"] == pytest.approx(1.0 / 2)
    assert res["speed_mae_ci"][0] <= 1.5 <= res["speed_mae_ci"][1]
    assert set(res["buckets"]) == {"magnitude", "sign"}
    assert sum(b["n"] for b in res["buckets"]["sign"]["speed"]) == 2


def test_evaluate_predictions_rejects_unparsed_inputs():
    with pytest.raises(ValueError, match="2 predictions but 1 targets"):
        evaluate_predictions([parse_answer(""), parse_answer("")], [{}])
    with pytest.raises(TypeError, match="parse_answer"):
        evaluate_predictions(["Speed: 1 m/s"], [{}])


def test_text_metrics_identical_vs_different():
    refs = [
        "The road ahead is clear.",
        "It keeps a safe distance from the slower car ahead.",
        "The car ahead is too close.",
        "It lets the merging car in.",
    ]
    same = text_metrics(refs, refs)
    assert same["bleu4"] == pytest.approx(1.0, abs=1e-6)
    assert same["cider"] > 5.0  # CIDEr-D of exact matches is ~10
    other = text_metrics(
        ["Bananas are yellow.", "I like trains very much indeed.", "Hello there.", "No."], refs
    )
    assert other["bleu4"] < 0.01 and other["cider"] < 0.1
    assert tokenize("It's 3.5 m/s, OK?") == "it's 3.5 m s ok"


def test_each_field_is_scored_on_its_own_and_failures_are_counted_per_field():
    from drivecode_hf.evaluation.answers import parse_answer
    from drivecode_hf.evaluation.metrics import evaluate_predictions

    full = {"speed": 10.0, "steer": 1.0, "accel": 0.5, "waypoints": [[1.0, 0.0]] * 6}
    drivegpt4 = {"speed": 12.0, "steer": -2.0}  # a dataset whose answers carry only speed and steering
    answers = [
        parse_answer("Speed: 11.0 m/s. Steering: 1.0 degrees. Acceleration: 0.5 m/s^2."),  # waypoints lost
        parse_answer("Speed: 12.5 m/s. Steering: -2.0 degrees."),
    ]
    assert answers[0].failed_fields == ["waypoints", "action", "justification"]
    m = evaluate_predictions(answers, [full, drivegpt4], n_boot=50)
    assert m["field_evaluated"] == {"speed": 2, "steer": 2, "accel": 1, "waypoints": 0}
    assert m["field_failures"] == {"speed": 0, "steer": 0, "accel": 0, "waypoints": 1}
    assert m["speed_mae"] == pytest.approx(0.75)  # both samples scored on speed
    assert m["parse_failures"] == 1  # the first lost its waypoints; the second has every field its target has


def test_text_metrics_say_which_tokenizer_scored_them(monkeypatch):
    import shutil

    from drivecode_hf.evaluation import metrics as M

    monkeypatch.setattr(shutil, "which", lambda name: None)  # no Java: the regex approximation
    out = M.text_metrics(["The road ahead is clear."], ["The road ahead is clear."])
    assert out["text_tokenizer"] == "regex" and out["bleu4"] > 0.9
    with pytest.raises(RuntimeError, match="java"):
        M.text_metrics(["a"], ["a"], tokenizer="ptb")
    with pytest.raises(ValueError, match="tokenizer"):
        M.text_metrics(["a"], ["a"], tokenizer="spacy")


def test_text_metrics_use_the_coco_ptb_tokenizer_when_java_is_there():
    import shutil

    from drivecode_hf.evaluation.metrics import text_metrics

    if shutil.which("java") is None:
        pytest.skip("no java on PATH: the PTB tokeniser cannot run")
    out = text_metrics(["The road ahead is clear."], ["The road ahead is clear."], tokenizer="ptb")
    assert out["text_tokenizer"] == "ptb" and out["bleu4"] > 0.9


def test_errors_by_group_matches_hand_values():
    from drivecode_hf.evaluation.comparison import errors_by_group

    nan = math.nan
    seed0 = {
        "speed": np.array([1.0, 3.0, 2.0]),
        "steer": np.array([3.0, 4.0, nan]),
        "waypoint": np.array([1.0, 2.0, 4.0]),
    }
    seed1 = {
        "speed": np.array([3.0, 1.0, 0.0]),
        "steer": np.array([4.0, 0.0, nan]),
        "waypoint": np.array([3.0, 2.0, 0.0]),
    }
    out = errors_by_group([seed0, seed1], ["a", "b", "a"])
    assert list(out) == ["a", "b"] and out["a"]["n"] == 2 and out["b"]["n"] == 1
    # speed RMSE in "a": seed 0 sqrt((1 + 4) / 2), seed 1 sqrt(9 / 2), then the mean of the two
    assert out["a"]["speed_rmse"] == pytest.approx((math.sqrt(2.5) + math.sqrt(4.5)) / 2)
    assert out["a"]["steer_rmse"] == pytest.approx(3.5)  # the unparsed (NaN) sample is left out
    assert out["a"]["waypoint_l2"] == pytest.approx((2.5 + 1.5) / 2)  # a mean, not an RMSE
    assert out["b"]["steer_rmse"] == pytest.approx(2.0)
    with pytest.raises(ValueError, match="one entry per group label"):
        errors_by_group([seed0], ["a", "b"])


def test_several_seeds_resample_test_samples_not_sample_seed_pairs():
    """S seeds answer the same N test samples: a bootstrap over test samples keeps each sample's S errors together.
    Three identical seeds then carry no more information than one (the same interval); treating the 3 N errors as
    independent, as pooling them did, narrows the interval by about sqrt(3)."""
    from drivecode_hf.evaluation.comparison import paired_comparisons, rmse_cis, seeds_bootstrap_ci

    rng = np.random.default_rng(1)
    a, b = np.abs(rng.normal(1.0, 1.0, 200)), np.abs(rng.normal(1.3, 1.0, 200))
    a[5] = b[9] = math.nan  # unparsed answers are left out, pairwise
    one = {"speed": a, "steer": a, "waypoint": a}
    three = {k: np.stack([v] * 3) for k, v in one.items()}
    for stat in (np.mean, rmse):
        single, stacked = (
            seeds_bootstrap_ci(a, stat=stat, n_bootstrap=300),
            seeds_bootstrap_ci(np.stack([a] * 3), stat=stat, n_bootstrap=300),
        )
        assert stacked == pytest.approx(single, rel=1e-9)
        flat = bootstrap_ci(np.concatenate([a] * 3)[np.isfinite(np.concatenate([a] * 3))], stat=stat, n=300)
        assert (flat[1] - flat[0]) < 0.75 * (single[1] - single[0])  # what pooling as independent rows gave
    for key, interval in rmse_cis(one, 300, 0).items():
        assert rmse_cis(three, 300, 0)[key] == pytest.approx(interval, rel=1e-9)
    pairs = {"drivecode": one, "text": {"speed": b, "steer": b, "waypoint": b}}
    pairs3 = {arm: {k: np.stack([v] * 3) for k, v in errors.items()} for arm, errors in pairs.items()}
    single, stacked = (
        paired_comparisons(pairs, "drivecode", 300, 0),
        paired_comparisons(pairs3, "drivecode", 300, 0),
    )
    for metric in ("speed", "waypoint"):
        s1, s3 = single["drivecode_vs_text"][metric], stacked["drivecode_vs_text"][metric]
        assert s3["diff"] == pytest.approx(s1["diff"]) and s3["ci"] == pytest.approx(s1["ci"], rel=1e-9)
        assert (s1["n"], s3["n"]) == (198, 3 * 198)


def test_a_sample_fails_only_for_fields_its_target_has():
    # DriveGPT4-style targets hold speed and steering only: an answer with exactly those has not failed.
    parsed = [parse_answer("Speed: 5.00 m/s. Steering: 1.00 degrees.")]
    out = evaluate_predictions(parsed, [{"speed": 5.0, "steer": 1.0}], n_boot=10)
    assert (out["parse_failures"], out["n_evaluated"]) == (0, 1)
    out = evaluate_predictions(parsed, [{"speed": 5.0, "steer": 1.0, "accel": 0.5}], n_boot=10)
    assert (out["parse_failures"], out["field_failures"]["accel"]) == (1, 1)


def test_a_paired_bootstrap_of_one_sample_gives_no_interval_nor_p_value():
    """Every resample of one pair is that pair: the bootstrap had reported [d, d] and p = 0.0, 'significant' for
    any difference of one sample."""
    from drivecode_hf.evaluation.comparison import seeds_paired_bootstrap

    for res in (
        paired_bootstrap([2.0], [0.5], n=50),
        paired_bootstrap([2.0, math.nan], [0.5, 1.0], n=50),  # one pair finite in both arms
        seeds_paired_bootstrap(np.array([[2.0], [3.0]]), np.array([[0.5], [1.0]]), n_bootstrap=50),
    ):
        assert res["diff"] == pytest.approx(1.75 if res["n"] == 2 else 1.5), res
        assert all(math.isnan(x) for x in (*res["ci"], res["p_a_not_better"], res["p_two_sided"])), res
    # Two samples bootstrap as before (their interval has width).
    two = seeds_paired_bootstrap(
        np.array([[2.0, 1.0], [3.0, 1.0]]), np.array([[0.5, 1.0], [1.0, 2.0]]), n_bootstrap=50
    )
    assert two["ci"][0] < two["ci"][1] and not math.isnan(two["p_two_sided"])


def test_rms_errors_do_not_overflow_and_one_value_has_no_interval():
    # Before, an error of 1e200 squared to inf (RMSE reported as null, i.e. "no answer parsed"), and one sample
    # gave a zero-width "95 %" interval [x, x].
    from drivecode_hf.evaluation.metrics import bootstrap_ci, normalised_l2, rmse

    assert rmse([1e200, 0.0]) == pytest.approx(1e200 / math.sqrt(2))
    assert normalised_l2([3e200, 4e200]) == pytest.approx(2.5e200)
    assert rmse([3.0, 4.0]) == pytest.approx(math.sqrt(12.5)) and rmse([0.0, 0.0]) == 0.0
    assert math.isnan(rmse([])) and math.isinf(rmse([math.inf, 1.0]))
    low, high = bootstrap_ci([2.07])
    assert math.isnan(low) and math.isnan(high)
    low, high = bootstrap_ci([1.0, 3.0])
    assert low < high


def test_a_non_finite_predicted_value_is_a_failed_field_and_a_non_finite_target_is_refused():
    # A ParsedAnswer built by hand (another model's output) may hold NaN or inf: it had made the speed RMSE NaN
    # (or inf) and counted as an answered sample, its A_delta a miss.
    from drivecode_hf.evaluation.answers import ParsedAnswer

    wps = [(float(k), 0.0) for k in range(1, 7)]
    target = {"speed": 10.0, "steer": 1.0, "waypoints": [list(p) for p in wps]}
    good = ParsedAnswer(speed=11.0, steer=1.0, waypoints=wps, ok=True)
    nan = ParsedAnswer(speed=math.nan, steer=1.0, waypoints=[(math.inf, 0.0), *wps[1:]], ok=True)
    out = evaluate_predictions([good, nan], [target, target], n_boot=10)
    assert out["speed_rmse"] == 1.0 and out["speed_acc_1"] == 100.0 and out["waypoint_l2"] == 0.0
    assert out["field_failures"] == {"speed": 1, "steer": 0, "accel": 0, "waypoints": 1}
    assert out["field_evaluated"] == {"speed": 1, "steer": 2, "accel": 0, "waypoints": 1}
    assert (out["parse_failures"], out["failed_indices"]) == (1, [1])
    assert "speed: not a finite number (nan)" in out["failure_reasons"][1]
    assert "waypoints: not a finite number" in out["failure_reasons"][1]
    with pytest.raises(ValueError, match=r"target 1 has steer = nan, not finite"):
        evaluate_predictions([good, good], [target, {**target, "steer": math.nan}], n_boot=10)


def test_buckets_refuse_a_non_finite_ground_truth_instead_of_dropping_samples():
    # A NaN ground truth made every magnitude bucket empty ([] for 4 samples) and left the sample out of the sign
    # buckets (n 0 + 0 + 3 of 4).
    for bucket in (bucket_by_magnitude, bucket_by_sign):
        with pytest.raises(
            ValueError, match=rf"{bucket.__name__}: ground truth 3 is nan, not finite \(1 such\)"
        ):
            bucket([1.0, 2.0, 3.0, math.nan], [1.0] * 4, n_boot=10)


@pytest.mark.parametrize("bad", ["", "   ", None, [], "...", ["It keeps a safe distance.", " - "]])
def test_text_metrics_refuse_a_sample_without_a_reference(bad):
    # A blank reference had been scored (BLEU-4 1.0 -> 0.67 for one such sample of three); None and [] raised a bare
    # TypeError / AssertionError naming nothing. A reference of punctuation only ("...") tokenises to nothing, and
    # had been scored as a blank one.
    refs = ["The road ahead is clear.", "It keeps a safe distance.", "The car ahead is slow."]
    with pytest.raises(ValueError, match=r"text_metrics: reference 1 is .*non-empty reference"):
        text_metrics(refs, [refs[0], bad, refs[2]], tokenizer="regex")
    assert text_metrics(refs, [[r, r] for r in refs], tokenizer="regex")["bleu4"] == pytest.approx(
        1.0, abs=1e-6
    )


def test_bucket_rmse_interval_does_not_overflow():
    # The bucket CI bootstrapped the squared errors: an error of 1e200 squared to inf, and the interval had been
    # [x, nan] beside a finite RMSE. Ordinary errors keep their interval exactly.
    from drivecode_hf.evaluation.metrics import bucket_by_sign

    errors = [1e200, 1.0, 2.0, 1.0]
    (bucket,) = [b for b in bucket_by_sign([5.0] * 4, errors, n_boot=200) if b["n"]]
    assert bucket["rmse"] == pytest.approx(5e199)
    assert bucket["ci"] == pytest.approx(list(bootstrap_ci(errors, stat=rmse, n=200, seed=2)))
    assert all(math.isfinite(x) for x in bucket["ci"])
    small = np.array([0.5, 1.0, 2.0, 3.0])
    (bucket,) = [b for b in bucket_by_sign([5.0] * 4, small, n_boot=200) if b["n"]]
    assert bucket["ci"] == [math.sqrt(x) for x in bootstrap_ci(small**2, n=200, seed=2)]


def test_an_answer_without_a_field_its_target_has_is_a_failed_sample():
    # A ParsedAnswer built by hand (ok, no steering) against a target with steering: field_failures counted the
    # field, but the sample had counted as evaluated (parse_failures 0, n_evaluated 2).
    from drivecode_hf.evaluation.answers import ParsedAnswer

    answers = [ParsedAnswer(speed=5.0, ok=True), ParsedAnswer(speed=5.0, steer=1.0, ok=True)]
    out = evaluate_predictions(answers, [{"speed": 5.0, "steer": 1.0}] * 2, n_boot=10)
    assert out["field_failures"]["steer"] == 1
    assert (out["n_evaluated"], out["parse_failures"], out["failed_indices"]) == (1, 1, [0])
    assert out["failure_reasons"] == {0: "steer: missing"}


def test_mean_absolute_errors_do_not_overflow_near_the_float_maximum():
    # np.mean summed first: two errors of 1.5e308 gave an MAE of inf (its CI [inf, inf], the paired difference
    # nan) beside a finite RMSE. Ordinary errors keep the plain mean exactly.
    big = np.array([1.5e308, 1.6e308, 1.0])
    assert mae(big) == pytest.approx(big[0] / 3 + big[1] / 3 + 1 / 3)
    assert all(math.isfinite(x) for x in bootstrap_ci(big, n=200))
    paired = paired_bootstrap(big, big / 2, n=200)
    assert paired["diff"] == pytest.approx(big[0] / 6 + big[1] / 6 + 1 / 6) and all(
        map(math.isfinite, paired["ci"])
    )
    rng = np.random.default_rng(0)
    small = rng.normal(size=500) * 3
    assert mae(small) == float(np.mean(np.abs(small)))
    idx = np.random.default_rng(0).integers(0, small.size, size=(200, small.size))
    low, high = np.quantile(small[idx].mean(axis=1), [0.025, 0.975])
    assert bootstrap_ci(small, n=200) == (float(low), float(high))


@pytest.mark.parametrize(
    "targets, message",
    [
        ({"speed": math.nan}, r"targets\['speed'\] = nan is not finite"),
        ({"steer": -math.inf}, r"targets\['steer'\] = -inf is not finite"),
        ({"waypoints": [[1.0, math.nan]] + [[1.0, 0.0]] * 5}, r"targets\['waypoints'\] = .* is not finite"),
        (
            {"waypoints": [1, 2, 3, 4, 5, 6]},
            r"targets\['waypoints'\] = \[1, 2, .* not a list of \(x, y\) pairs",
        ),
        ([1.0, 2.0], r"targets is a list, not a dict"),
    ],
)
def test_check_scoring_targets_refuses_what_evaluate_predictions_would_refuse_after_the_answers(
    targets, message
):
    """check_scoring_targets runs before any answer is generated (the CLI; DriveCodeTrainer's generation_samples,
    before training): a NaN or inf target passed it, and evaluate_predictions refused it only at the first
    evaluation, after the answers (hours into training); waypoints of numbers and targets that are no dict had
    raised a bare TypeError / AttributeError."""
    from drivecode_hf.evaluation.metrics import check_scoring_targets

    with pytest.raises(ValueError, match=r"^src: sample 1 \(id='b'\): " + message):
        check_scoring_targets(
            [{"id": "a", "targets": {"speed": 1.0}}, {"id": "b", "targets": targets}], "src"
        )
    check_scoring_targets([{"targets": None}, {"targets": {"speed": 1.0, "waypoints": None}}], "src")  # fine


def test_tokenize_keeps_words_of_any_script_whole_as_the_ptb_tokeniser_does():
    """The regex tokeniser took ASCII letters only: "fährt" was scored as the words "f" and "hrt", and a reference
    in Chinese held no word (text_metrics refused it, and `drivecode eval` left it out of the text metrics even
    where PTB, which keeps it whole, scores them). ASCII text tokenises as before."""
    assert tokenize("Der Wagen fährt geradeaus, naïve Café!") == "der wagen fährt geradeaus naïve café"
    assert tokenize("前方道路畅通。") == "前方道路畅通"
    assert tokenize("lane_keep: It's 3.5 m/s, OK?") == "lane keep it's 3.5 m s ok"
    out = text_metrics(["Der Wagen fährt geradeaus"], ["Der Wagen fährt geradeaus"], tokenizer="regex")
    assert out["bleu4"] > 0.9
    text_metrics(["前方道路畅通"], ["前方道路畅通"], tokenizer="regex")  # a reference with a word: scored


@pytest.mark.parametrize("newline", ["\r\n", "\r", "\u2028", "\x0c"])
def test_a_text_with_a_line_break_does_not_shift_the_ptb_texts(newline):
    """pycocoevalcap sends the texts to the Java PTB tokeniser one a line, replacing only "\\n" in them: a reference
    with "\\r\\n" (a Windows file) became two lines, and every later text was scored against the one before it
    (BLEU-4 3e-5 for three answers equal to their references)."""
    import shutil

    if shutil.which("java") is None:
        pytest.skip("no java on PATH: the PTB tokeniser cannot run")
    refs = ["the road ahead is clear", "a car merges from the right", "the leader brakes hard now"]
    broken = [refs[0].replace(" is ", f" is{newline}"), *refs[1:]]
    out = text_metrics(refs, broken, tokenizer="ptb")
    assert out["bleu4"] > 0.99 and out["cider"] == pytest.approx(
        text_metrics(refs, refs, tokenizer="ptb")["cider"]
    )
    assert text_metrics([broken[0], *refs[1:]], refs, tokenizer="ptb")["bleu4"] > 0.99  # in an answer too


@pytest.mark.parametrize(
    "kwargs, message",
    [({"n": 0}, r"n \(resamples\) must be an int >= 1, got 0"), ({"n": 2.5}, "got 2.5"),
     ({"alpha": 1.5}, r"alpha must lie in \(0, 1\)"), ({"alpha": 0.0}, "alpha")],
)  # fmt: skip
def test_bootstraps_refuse_no_resamples_and_an_alpha_outside_0_1(kwargs, message):
    """n = 0 failed inside np.quantile ('index -1 is out of bounds for axis 0 with size 0'), and alpha = 1.5 gave
    the "interval" (2.0, 1.5), its low above its high."""
    with pytest.raises(ValueError, match=r"^bootstrap_ci: .*" + message):
        bootstrap_ci([1.0, 2.0], **kwargs)
    with pytest.raises(ValueError, match=r"^paired_bootstrap: .*" + message):
        paired_bootstrap([1.0, 2.0], [2.0, 3.0], **kwargs)
    assert bootstrap_ci([1.0, 2.0], n=np.int64(50)) == bootstrap_ci(
        [1.0, 2.0], n=50
    )  # (a numpy int is an int)
