"""The statistics over training seeds (`evaluation.comparison`): each interval is of the number it stands beside."""

import math

import numpy as np
import pytest

from drivecode_hf.evaluation.comparison import (
    aggregate_seeds,
    finite_mean,
    paired_comparisons,
    paired_over_seeds,
    seeds_bootstrap_ci,
    seeds_paired_bootstrap,
)
from drivecode_hf.evaluation.metrics import bootstrap_ci, paired_bootstrap, rmse


def _reference_ci(errors, stat, n_bootstrap, seed):
    """Resample test samples (columns with a finite entry), each with all its seeds; per resample, the mean over
    seeds of each seed's `stat` on its finite entries. Written plainly, to check the vectorised one."""
    v = np.asarray(errors, dtype=float)
    v = v[:, np.isfinite(v).any(axis=0)]
    idx = np.random.default_rng(seed).integers(0, v.shape[1], size=(n_bootstrap, v.shape[1]))
    stats = [finite_mean([stat(r[np.isfinite(r)]) for r in v[:, row] if np.isfinite(r).any()]) for row in idx]
    return list(np.quantile(stats, [0.025, 0.975]))


def _two_seeds(rng, n=300, scales=(0.2, 3.0)):
    return np.abs(np.stack([rng.normal(0, s, n) for s in scales]))


def _per_seed(errors):
    return [
        {"speed_rmse": rmse(e), "steer_rmse": 1.0, "waypoint_l2": 1.0, "field_failures": {}, "n": e.size}
        for e in errors
    ]


def test_seed_ci_is_of_the_headline_mean_of_per_seed_values():
    """Two seeds, one good and one bad: the headline speed RMSE is the mean of the two seeds' RMSEs (1.6), the RMSE
    of the pooled errors is 2.1. The CI must be of the first (it had been of the pooled RMSE, [1.99, 2.30], and
    missed its own headline)."""
    rng = np.random.default_rng(1)
    speed = _two_seeds(rng)
    pooled = {"speed": speed, "steer": np.ones_like(speed), "waypoint": np.ones_like(speed)}
    agg = aggregate_seeds(_per_seed(speed), pooled, 1000, 0)
    assert agg["speed_rmse"] == pytest.approx((rmse(speed[0]) + rmse(speed[1])) / 2)
    low, high = agg["speed_rmse_ci"]
    assert low < agg["speed_rmse"] < high
    assert high < rmse(speed.ravel())  # nowhere near the pooled RMSE
    assert agg["speed_rmse_ci"] == pytest.approx(_reference_ci(speed, rmse, 1000, 0), rel=1e-9)


@pytest.mark.parametrize("stat", [np.mean, rmse, np.median])
def test_seed_ci_with_unequal_counts_per_seed_averages_seeds_not_entries(stat):
    """Seeds that parse different numbers of samples: seed 0 has 10 finite waypoint errors of 1, seed 1 has 100 of
    5. The headline (mean of seed means) is 3; the pooled mean of the 110 entries, 4.6, had been what the CI
    described. `np.median` checks the unvectorised path."""
    w = np.array([[1.0] * 10 + [math.nan] * 90, [5.0] * 100])
    assert seeds_bootstrap_ci(w, stat=stat, n_bootstrap=200) == pytest.approx([3.0, 3.0])
    rng = np.random.default_rng(2)
    v = np.abs(rng.normal(1.0, 1.0, (3, 60)))
    v[0, :20] = v[1, 50:] = v[2, 7] = math.nan
    assert seeds_bootstrap_ci(v, stat=stat, n_bootstrap=300, seed=4) == pytest.approx(
        _reference_ci(v, stat, 300, 4), rel=1e-9
    )


def test_seeds_paired_difference_is_the_difference_of_the_headlines():
    """The paired table's drivecode-minus-text difference is the mean over seeds of each seed's RMSE difference,
    which is the difference of the two arms' headline RMSEs and `paired_over_seeds`' mean (the pooled RMSEs'
    difference, +1.18 against a +0.66 headline difference, had been reported)."""
    rng = np.random.default_rng(1)
    a, b = _two_seeds(rng), _two_seeds(rng, scales=(1.0, 1.0))
    arms = {
        "drivecode": {"speed": a, "steer": np.ones_like(a), "waypoint": a},
        "text": {"speed": b, "steer": np.ones_like(b), "waypoint": b},
    }
    heads = {arm: aggregate_seeds(_per_seed(e["speed"]), e, 200, 0)["speed_rmse"] for arm, e in arms.items()}
    res = paired_comparisons(arms, "drivecode", 1000, 0)["drivecode_vs_text"]
    over = paired_over_seeds(
        {arm: _per_seed(e["speed"]) for arm, e in arms.items()}, "drivecode", keys=("speed_rmse",)
    )
    assert res["speed"]["diff"] == pytest.approx(heads["drivecode"] - heads["text"], rel=1e-12)
    assert res["speed"]["diff"] == pytest.approx(over["drivecode_vs_text"]["speed_rmse"]["mean"], rel=1e-12)
    assert res["speed"]["ci"][0] < res["speed"]["diff"] < res["speed"]["ci"][1]
    means = [np.mean(x) - np.mean(y) for x, y in zip(a, b)]
    assert res["waypoint"]["diff"] == pytest.approx(np.mean(means), rel=1e-12)
    # Against the same resampling written plainly, for a statistic the vectorised path does not cover too.
    a[0, :5] = b[1, 3] = math.nan
    for stat in (rmse, np.median):
        out = seeds_paired_bootstrap(a, b, stat=stat, n_bootstrap=300, seed=3)
        both = np.isfinite(a) & np.isfinite(b)
        cols = both.any(axis=0)  # sample 3 is paired in no seed: left out of the resampling
        x_a, x_b, both = a[:, cols], b[:, cols], both[:, cols]
        idx = np.random.default_rng(3).integers(0, x_a.shape[1], size=(300, x_a.shape[1]))
        diffs = [
            np.mean([stat(x[row][k[row]]) - stat(y[row][k[row]]) for x, y, k in zip(x_a, x_b, both)])
            for row in idx
        ]
        observed = np.mean([stat(x[k]) - stat(y[k]) for x, y, k in zip(x_a, x_b, both)])
        assert out["diff"] == pytest.approx(observed, rel=1e-12)
        assert out["ci"] == pytest.approx(list(np.quantile(diffs, [0.025, 0.975])), rel=1e-9)
        assert out["n"] == int(both.sum())


def test_one_seed_gives_exactly_the_plain_bootstraps():
    rng = np.random.default_rng(5)
    a, b = np.abs(rng.normal(1.0, 1.0, 80)), np.abs(rng.normal(1.2, 1.0, 80))
    a[3] = b[10] = math.nan
    fa, both = np.isfinite(a), np.isfinite(a) & np.isfinite(b)
    for stat in (np.mean, rmse, np.median):
        plain = list(bootstrap_ci(a[fa], stat=stat, n=300, seed=2))
        assert seeds_bootstrap_ci(a, stat=stat, n_bootstrap=300, seed=2) == plain
        assert seeds_bootstrap_ci(a[None, :], stat=stat, n_bootstrap=300, seed=2) == plain
        paired = paired_bootstrap(a[both], b[both], stat=stat, n=300, seed=2)
        assert seeds_paired_bootstrap(a, b, stat=stat, n_bootstrap=300, seed=2) == paired
        assert seeds_paired_bootstrap(a[None, :], b[None, :], stat=stat, n_bootstrap=300, seed=2) == paired


def test_seeds_paired_bootstrap_without_a_pair_is_nan_in_both_shapes():
    """No sample both arms answered: the `(S, N)` path had said p_two_sided 0.0 (the `(N,)` path NaN)."""
    a, b = np.array([[1.0, math.nan], [1.0, math.nan]]), np.array([[math.nan, 1.0], [math.nan, 1.0]])
    for x, y in ((a, b), (a[0], b[0]), (a[:1], b[:1])):
        res = seeds_paired_bootstrap(x, y, n_bootstrap=50)
        assert res["n"] == 0
        assert all(
            math.isnan(v) for v in (res["diff"], *res["ci"], res["p_a_not_better"], res["p_two_sided"])
        )
    # A pair in one seed only: that seed's difference, with a finite p.
    a[1, 1], b[1, 1] = 3.0, 1.0
    b[1, 0] = 2.0
    res = seeds_paired_bootstrap(a, b, n_bootstrap=50)
    assert (res["n"], res["diff"]) == (2, 0.5) and 0 < res[
        "p_two_sided"
    ] < 1  # -1 when both draws are sample 0


def test_seed_interval_uses_the_t_quantile_of_its_degrees_of_freedom():
    """The t-interval over seeds had used df 10's quantile (2.228) for every larger sample."""
    from drivecode_hf.evaluation.comparison import _t975, seed_interval

    known = {1: 12.706, 2: 4.303, 3: 3.182, 5: 2.571, 10: 2.228, 20: 2.086, 29: 2.045, 30: 2.042, 120: 1.980}
    for df, t in known.items():
        assert _t975(df) == pytest.approx(t, abs=5e-4)
    assert _t975(1000) == pytest.approx(1.9623, abs=1e-4) and _t975(1001) == pytest.approx(1.9623, abs=1e-4)
    assert _t975(10**9) == pytest.approx(1.959964, abs=1e-6)
    for n in (2, 3, 11, 30):
        v = np.r_[np.zeros(n // 2), np.ones(n - n // 2)]
        low, high = seed_interval(list(v))
        assert (high - v.mean()) / (v.std(ddof=1) / math.sqrt(n)) == pytest.approx(known[n - 1], abs=5e-4)
    assert all(math.isnan(x) for x in seed_interval([1.0, None, math.nan]))  # one finite value: no interval


def test_seeds_statistic_is_the_point_of_seeds_bootstrap_ci():
    """What a caller reports beside `seeds_bootstrap_ci`: the mean of per-seed values, not the pooled mean (they
    differ when seeds have different numbers of finite entries, e.g. a closed-loop metric NaN in some episodes)."""
    from drivecode_hf.evaluation.comparison import seeds_statistic

    w = np.array([[1.0] * 2 + [math.nan] * 8, [0.0] * 10])
    assert seeds_statistic(w) == 0.5 and np.nanmean(w) == pytest.approx(1 / 6)
    assert seeds_statistic(np.stack([w[1], [math.nan] * 10])) == 0.0  # a seed without a value is left out
    assert math.isnan(seeds_statistic(np.full((2, 3), math.nan))) and math.isnan(seeds_statistic([]))
    v = np.abs(np.random.default_rng(0).normal(1.0, 1.0, (3, 40)))
    v[1, :9] = math.nan
    for stat in (np.mean, rmse, np.median):
        assert seeds_statistic(v, stat) == pytest.approx(
            np.mean([stat(r[np.isfinite(r)]) for r in v]), rel=1e-12
        )
        assert seeds_statistic(v[1], stat) == stat(v[1][np.isfinite(v[1])])  # one seed: exactly `stat`
        low, high = seeds_bootstrap_ci(v, stat=stat, n_bootstrap=300)
        assert low < seeds_statistic(v, stat) < high


def test_one_test_sample_gives_no_interval_over_seeds_either():
    # As bootstrap_ci: one sample resamples to itself, and the "95 %" interval [2.5, 2.5] passed for certainty.
    from drivecode_hf.evaluation.comparison import seeds_bootstrap_ci

    assert all(math.isnan(x) for x in seeds_bootstrap_ci(np.array([[2.0], [3.0]])))
    assert all(math.isnan(x) for x in seeds_bootstrap_ci(np.array([[2.0, np.nan], [3.0, np.nan]])))
    low, high = seeds_bootstrap_ci(np.array([[2.0, 4.0], [3.0, 5.0]]))
    assert low < high


def test_a_seed_interval_of_a_bounded_metric_stays_in_its_range():
    """Two seeds' driving scores 0.1 and 0.9 gave [-4.6, 5.6] (t = 12.7): values no driving score takes. Cut at
    the range it covers the true mean whenever the uncut one does; the mean is unchanged."""
    from drivecode_hf.evaluation.comparison import NON_NEGATIVE, aggregate_seeds, seed_interval

    low, high = seed_interval([0.1, 0.9])
    assert low < -4 and high > 5
    assert seed_interval([0.1, 0.9], (0.0, 1.0)) == [0.0, 1.0]
    assert seed_interval([0.4, 0.5, 0.6], (0.0, 1.0)) == seed_interval([0.4, 0.5, 0.6])  # inside: untouched
    assert seed_interval([0.1, 0.9], NON_NEGATIVE) == [0.0, high]
    per_seed = [{"speed_rmse": 0.1, "n": 4}, {"speed_rmse": 0.9, "n": 4}]
    pooled = {name: np.ones((2, 4)) for name in ("speed", "steer", "waypoint")}
    out = aggregate_seeds(per_seed, pooled, n_bootstrap=20, seed=0)
    assert out["speed_rmse"] == pytest.approx(0.5) and out["speed_rmse_seed_ci"] == [0.0, pytest.approx(high)]


def test_arms_with_other_seeds_or_samples_are_refused_not_paired_short():
    # An arm with a training seed fewer had been zipped against the reference's first seeds (3 vs 2 seeds gave 2
    # "paired" differences), and a metric missing in one seed raised a TypeError naming nothing.
    ref = [{"speed_rmse": 1.0, "steer_rmse": 1.0, "waypoint_l2": 1.0}] * 3
    short = [{"speed_rmse": 2.0, "steer_rmse": 2.0, "waypoint_l2": 2.0}] * 2
    with pytest.raises(ValueError, match=r"3 training seeds of 'drivecode' but 2 of 'text'"):
        paired_over_seeds({"drivecode": ref, "text": short}, "drivecode")
    gap = [*short, {"speed_rmse": None, "steer_rmse": 2.0, "waypoint_l2": 2.0}]
    res = paired_over_seeds({"drivecode": ref, "text": gap}, "drivecode")["drivecode_vs_text"]["speed_rmse"]
    assert res["diffs"][:2] == [-1.0, -1.0] and math.isnan(res["diffs"][2]) and res["mean"] == -1.0
    # Per-sample errors of arms on other test samples (or seeds): named, not broadcast.
    ones = {m: np.ones((3, 10)) for m in ("speed", "steer", "waypoint")}
    for other in ((2, 10), (1, 10), (10,), (3, 8)):
        with pytest.raises(
            ValueError, match=r"speed errors of 'drivecode' are shaped \(3, 10\) but those of 'text'"
        ):
            paired_comparisons(
                {"drivecode": ones, "text": {m: np.ones(other) for m in ones}}, "drivecode", 20, 0
            )


def test_field_counts_over_seeds_are_per_seed_like_n_and_parse_failures():
    # 2 speed failures in each of 3 seeds of 10 samples had been reported as field_failures 6 beside n 10.
    per_seed = [
        {"n": 10, "parse_failures": f, "field_failures": {"speed": f}, "field_evaluated": {"speed": 10 - f}}
        for f in (2, 2, 5)
    ]
    pooled = {m: np.ones((3, 10)) for m in ("speed", "steer", "waypoint")}
    out = aggregate_seeds(per_seed, pooled, 20, 0)
    assert (out["n"], out["parse_failures"]) == (10, 3.0)
    assert out["field_failures"] == {"speed": 3.0} and out["field_evaluated"] == {"speed": 7.0}


def test_a_number_seed_0_lacks_is_still_the_mean_of_the_seeds_that_have_it():
    # Seed 0's value alone had decided whether a key was averaged: None there (a NaN read back from results.json)
    # or no such key dropped the other seeds' values, and the headline cell read "n/a" beside its seed interval.
    per_seed = [
        {"n": 3, "speed_rmse": None, "final_train_loss": None},
        {"n": 3, "speed_rmse": 2.0, "final_train_loss": 0.5, "train_seconds": 7},
        {"n": 3, "speed_rmse": 4.0, "final_train_loss": 0.7, "train_seconds": 9},
    ]
    pooled = {m: np.ones((3, 3)) for m in ("speed", "steer", "waypoint")}
    out = aggregate_seeds(per_seed, pooled, 20, 0)
    assert out["speed_rmse"] == 3.0 and out["speed_rmse_seeds"] == [None, 2.0, 4.0]
    assert out["final_train_loss"] == pytest.approx(0.6) and out["train_seconds"] == 8.0
    assert list(out)[:4] == ["n_seeds", "n", "speed_rmse", "final_train_loss"]  # seed 0's order first


def test_per_sample_errors_skip_fields_a_target_does_not_have():
    # An OmniDrive target has no speed, a BDD-X one no waypoints: these had raised TypeError / "shapes differ".
    from drivecode_hf.evaluation.answers import ParsedAnswer
    from drivecode_hf.evaluation.comparison import per_sample_errors

    wps = [(float(k), 0.0) for k in range(1, 7)]
    answer = ParsedAnswer(speed=5.0, steer=1.0, waypoints=wps, ok=True)
    targets = [
        {"speed": None, "steer": None, "waypoints": [[x, y + 1.0] for x, y in wps]},
        {"speed": 4.0, "steer": 3.0, "waypoints": None},
        {"speed": 6.0},
        None,
    ]
    err = per_sample_errors([answer] * 4, targets)
    np.testing.assert_array_equal(err["speed"], [np.nan, 1.0, 1.0, np.nan])
    np.testing.assert_array_equal(err["steer"], [np.nan, 2.0, np.nan, np.nan])
    np.testing.assert_array_equal(err["waypoint"], [1.0, np.nan, np.nan, np.nan])
    with pytest.raises(ValueError, match="2 answers but 1 targets"):
        per_sample_errors([answer, answer], targets[:1])


def test_seed_rmse_intervals_and_paired_differences_do_not_overflow():
    # With several seeds the RMSE of each resample squared the errors: one error of 1e200 made the statistic, its
    # interval and the paired difference NaN, and the paired p-value 0 ("significant").
    from drivecode_hf.evaluation.comparison import seeds_statistic

    errors = np.array([[1e200, 1.0, 2.0, 1.0], [1e200, 2.0, 1.0, 1.0]])
    assert seeds_statistic(errors, rmse) == pytest.approx(5e199)
    low, high = seeds_bootstrap_ci(errors, rmse, n_bootstrap=200)
    assert 1.0 <= low < high <= 1e200
    res = seeds_paired_bootstrap(errors, errors / 2, rmse, n_bootstrap=200)
    assert res["diff"] == pytest.approx(2.5e199) and res["p_a_not_better"] == 1.0
    assert all(math.isfinite(x) for x in res["ci"])


def test_aggregate_probe_takes_the_expert_and_scenes_over_every_seed():
    # Seed 0's expert and scene count had been reported beside the other seeds' mean response and ratio: a seed
    # whose answers did not parse in one scene gave "response 1.07, expert 1.33 (seed 0's scenes), 3 scenes", and
    # the other seed order "expert 0.80, 2 scenes". With the same scenes in every seed the output is as before.
    from drivecode_hf.evaluation.comparison import aggregate_probe

    def seed(model, expert, n):
        return {"gap": {"model": model, "model_ci": [0.0, 9.0], "expert": expert, "expert_ci": [1.0, 2.0],
                        "ratio": model / expert, "n_scenes": n, "unit": "m/s per 10 m"}}  # fmt: skip

    for order in ((seed(4 / 3, 4 / 3, 3), seed(0.8, 0.8, 2)), (seed(0.8, 0.8, 2), seed(4 / 3, 4 / 3, 3))):
        gap = aggregate_probe(list(order))["gap"]
        assert gap["expert"] == pytest.approx(16 / 15) and gap["model"] == pytest.approx(16 / 15)
        assert gap["n_scenes"] == 2 and gap["n_scenes_seeds"] == [
            order[0]["gap"]["n_scenes"],
            order[1]["gap"]["n_scenes"],
        ]
        assert gap["ratio"] == pytest.approx(1.0) and all(map(math.isfinite, gap["expert_ci"]))
    same = aggregate_probe([seed(0.3, 0.1, 3), seed(0.5, 0.1, 3), seed(0.4, 0.1, 3)])["gap"]
    assert same["expert"] == 0.1 and same["expert_ci"] == [1.0, 2.0] and same["n_scenes"] == 3
    assert "n_scenes_seeds" not in same
    from drivecode_hf.demo import _probe_markdown

    rows = _probe_markdown({"drivecode": aggregate_probe(list(order)), "text": {"gap": same}})
    assert rows[-2].endswith("| 2-3 (by seed) |") and rows[-1].endswith("| 3 |")
    nan = aggregate_probe([seed(0.3, math.nan, 0), seed(0.5, math.nan, 0)])["gap"]
    assert math.isnan(nan["expert"]) and nan["expert_ci"] == [1.0, 2.0] and "n_scenes_seeds" not in nan


def test_aggregate_probe_counts_none_as_missing():
    # A probe read back from JSON holds its NaN as None (json_safe): math.isnan(None) had raised TypeError beside a
    # seed whose expert was NaN or a number, as aggregate_seeds now counts None as missing.
    from drivecode_hf.evaluation.comparison import aggregate_probe

    def seed(model, expert, n):
        return {"gap": {"model": model, "model_ci": [None, None], "expert": expert, "expert_ci": [None, None],
                        "ratio": None if None in (model, expert) else model / expert, "n_scenes": n, "unit": "m/s"}}  # fmt: skip

    none = aggregate_probe([seed(None, math.nan, 0), seed(None, None, 0)])["gap"]
    assert math.isnan(none["expert"]) and none["n_scenes"] == 0 and "n_scenes_seeds" not in none
    assert math.isnan(none["model"]) and math.isnan(none["ratio"]) and none["ratio_seeds"] == [None, None]
    one = aggregate_probe([seed(0.4, 0.2, 3), seed(0.5, None, 3)])["gap"]
    assert one["expert"] == 0.2 and one["model"] == pytest.approx(0.45) and one["ratio"] == 2.0
    assert one["n_scenes_seeds"] == [3, 3]
