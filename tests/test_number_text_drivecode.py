"""Tests of `number_text_drivecode`: which numbers become quantities, how they are parsed, united, paired and written."""

from __future__ import annotations

import math
import warnings

import pytest

from drivecode_hf.models.drivecode.number_text_drivecode import (
    NUMBER_TOKEN,
    UNITS,
    NumberScanner,
    NumberTextConfig,
    extract_numbers,
    format_number,
    parse_number,
    replace_numbers,
    written_decimals,
)

PAPER_IN = "The video length is 8 seconds. There are 5 vehicles ahead within a distance of 10.5 meters"
PAPER_OUT = (
    "The video length is <number_token> seconds. There are 5 vehicles ahead within a distance of "
    "<number_token> meters"
)


def test_paper_example_exact():
    text, values, spans = replace_numbers(PAPER_IN)
    assert text == PAPER_OUT
    assert values == [8.0, 10.5]
    assert [(s.kind, s.unit) for s in spans] == [("time", "seconds"), ("distance", "meters")]


@pytest.mark.parametrize("variant", ["3", "3.0", "3.00", "3e0", "+3", "30e-1", "0.3E1"])
def test_decimal_variants_parse_to_same_float(variant):
    assert parse_number(variant) == 3.0
    (span,) = extract_numbers(f"speed {variant} m/s")
    assert span.value == 3.0 and span.is_quantity


def test_parse_number_rejects_non_numbers():
    with pytest.raises(ValueError, match="'3 m'"):
        parse_number("3 m")


# (text, expected quantity texts in order, expected text-kept (text, reason) pairs)
TRICKY = [
    # counts of objects stay text; physical quantities do not
    ("There are 5 vehicles and 2 pedestrians.", [], [("5", "count"), ("2", "count")]),
    ("The rig has 6 cameras.", [], [("6", "count")]),
    ("3 parked cars are 12.5 m away.", ["12.5"], [("3", "count")]),
    ("1 lane is closed for 30 s.", ["30"], [("1", "count")]),
    ("Keep 5 m from the 2 bikes.", ["5"], [("2", "count")]),
    ("There are 3.5 vehicles", ["3.5"], []),  # not an integer: not a count
    # identifiers and names
    ("Follow route_07 in Town05 with cam3.", [], []),  # digits inside words are not numbers at all
    (
        "Ego in lane 3 of 4, offset 0.5 m.",
        ["0.5"],
        [("3", "identifier"), ("4", "identifier")],
    ),  # index of total
    (
        "Drive in lane 2 of Town 05 past camera 3.",
        [],
        [("2", "identifier"), ("05", "identifier"), ("3", "identifier")],
    ),
    (
        "Model GPT-4 and a 7B Llama 3 see a 3D box #4.",
        [],
        [
            ("4", "identifier"),
            ("7", "identifier"),
            ("3", "identifier"),
            ("3", "identifier"),
            ("4", "identifier"),
        ],
    ),
    # list markers, dates, versions
    ("1. Slow down\n2) Turn left", [], [("1", "list_marker"), ("2", "list_marker")]),
    (
        "Recorded 2023-05-12 at 12:30 with CARLA 0.9.10.",
        [],
        [("2023", "date"), ("12", "date"), ("0.9", "version")],
    ),
    # a sign before a clock time is no part of a number: "-12:30" had read as -12 and the date ":30"
    ("stops at -12:30, speed 5 m/s", ["5"], [("-12", "date")]),
    # signs and scientific notation
    ("steering -0.12, yaw rate +1.5e-2 rad/s, x=-3", ["-0.12", "+1.5e-2", "-3"], []),
    ("offset 2e3 m and .5 s", ["2e3", ".5"], []),
    # ranges: the hyphen after a digit is not a sign
    ("speed 10-15 m/s", ["10", "15"], []),
    # units (attached or spaced) and consumed unit digits
    ("accel 2m/s^2 then 3 m/s², 10km/h, 20 mph, 90°", ["2", "3", "10", "20", "90"], []),
    # sentence-final dot is not a decimal point
    ("The gap is 8. Then 4 s later.", ["8", "4"], []),
    # pairs
    ("Waypoints [(1.0, 2.5), (3, -4)] and [5, 6]", ["1.0", "2.5", "3", "-4", "5", "6"], []),
]


@pytest.mark.parametrize(("text", "quantities", "kept"), TRICKY, ids=[t[0][:40] for t in TRICKY])
def test_tricky_strings(text, quantities, kept):
    spans = extract_numbers(text)
    assert [s.text for s in spans if s.is_quantity] == quantities
    assert [(s.text, s.reason) for s in spans if not s.is_quantity] == kept


UNITS_TABLE = [
    ("speed 5 m/s", "speed", "m/s"),
    ("speed 36 km/h", "speed", "km/h"),
    ("speed 20 mph", "speed", "mph"),
    ("accel 1.5 m/s^2", "acceleration", "m/s^2"),
    ("heading 30 deg", "angle", "deg"),
    ("heading 30 degrees", "angle", "degrees"),
    ("steer 0.1 rad", "angle", "rad"),
    ("steer 0.1 radians", "angle", "radians"),
    ("within 7 meters", "distance", "meters"),
    ("within 7 m", "distance", "m"),
    ("for 2 s", "time", "s"),
    ("for 2 seconds", "time", "seconds"),
    ("at (1.5, 2.5)", "coordinate", ""),
    ("speed is 4.2", "speed", ""),  # keyword before the number
    ("steering angle -0.3", "angle", ""),
    ("throttle 0.5", "scalar", ""),
    ("speed 3 and throttle 0.5", "scalar", ""),  # the keyword window stops at the previous number
]


@pytest.mark.parametrize(("text", "kind", "unit"), UNITS_TABLE)
def test_units_and_kinds(text, kind, unit):
    last = [s for s in extract_numbers(text) if s.is_quantity][-1]
    assert (last.kind, last.unit) == (kind, unit)


def test_more_minutes_is_not_a_unit():
    # "m" must not match the start of a word
    (span,) = extract_numbers("wait 5 more seconds")
    assert span.unit == "" and span.kind == "scalar"


def test_pairs_indexed_in_order():
    spans = [s for s in extract_numbers("path (1, 2) then [3.5, -4] then (5,6)") if s.is_quantity]
    assert [(s.pair_index, s.pair_role) for s in spans] == [(0, 0), (0, 1), (1, 0), (1, 1), (2, 0), (2, 1)]
    assert {s.kind for s in spans} == {"coordinate"}


def test_triple_is_not_a_pair():
    spans = extract_numbers("point (1, 2, 3)")
    assert all(s.pair_index == -1 for s in spans)


def test_unit_conversion_to_canonical_and_back():
    sc = NumberScanner(NumberTextConfig(convert_units=True))
    text, values, spans = sc.replace("speed 36 km/h, 10 mph, 5 m/s, steer 0.5 rad, 2 km")
    assert text.count(NUMBER_TOKEN) == 5
    assert values == pytest.approx([10.0, 4.4704, 5.0, math.degrees(0.5), 2000.0])
    # the unit text stays, so filling writes each value back in its written unit
    assert sc.fill(text, values) == "speed 36 km/h, 10 mph, 5 m/s, steer 0.5 rad, 2 km"


def test_fill_keeps_adjacent_numbers_apart():
    """Two generated numbers with nothing between them had been written as one text ("-0.05" and "0.01" as
    "-0.050.01", which reads back as other numbers); a blank keeps them apart, and only between two numbers."""
    sc = NumberScanner()
    text = f"offsets {NUMBER_TOKEN}{NUMBER_TOKEN}{NUMBER_TOKEN} m"
    filled = sc.fill(text, [-0.05, 0.01, 2.5])
    assert filled == "offsets -0.05 0.01 2.5 m"
    assert sc.replace(filled)[1] == pytest.approx([-0.05, 0.01, 2.5])
    assert sc.fill(text, [-0.05, math.nan, 2.5]) == f"offsets -0.05{NUMBER_TOKEN}2.5 m"
    assert sc.fill(f"a {NUMBER_TOKEN} {NUMBER_TOKEN}", [1.0, 2.0]) == "a 1 2"


def test_fill_keeps_a_number_apart_from_the_word_before():
    """A number generated right after a word had been written glued to it ("speed" and 5 as "speed5", which the
    scanner reads as an identifier, not a number); a blank keeps it apart, only after a word character or a dot."""
    sc = NumberScanner()
    cases = {
        f"speed{NUMBER_TOKEN} m/s": ([5.0], "speed 5 m/s"),
        f"speed{NUMBER_TOKEN} m/s.": (
            [-5.0],
            "speed -5 m/s.",
        ),  # (glued, "speed-5" reads as an identifier too)
        f"lane_2{NUMBER_TOKEN}": ([1.5], "lane_2 1.5"),
        f"gap{NUMBER_TOKEN}{NUMBER_TOKEN} m": ([1.0, 2.0], "gap 1 2 m"),
        # Any script's word characters and a dot: the scanner reads no number after them either.
        f"速度{NUMBER_TOKEN} m/s": ([5.3], "速度 5.3 m/s"),
        f"vitesse_é{NUMBER_TOKEN} m/s": ([5.3], "vitesse_é 5.3 m/s"),
        f"at.{NUMBER_TOKEN} m/s": ([5.3], "at. 5.3 m/s"),
        # No blank after a bracket, a colon, a sign or range hyphen, or a blank; none after the number.
        f"at ({NUMBER_TOKEN},{NUMBER_TOKEN})": ([1.0, -2.0], "at (1,-2)"),
        f"Speed:{NUMBER_TOKEN}m/s": ([3.0], "Speed:3m/s"),
        f"gap 10-{NUMBER_TOKEN} m, steer -{NUMBER_TOKEN} deg": ([15.0, 2.0], "gap 10-15 m, steer -2 deg"),
        f"{NUMBER_TOKEN}x faster": ([2.0], "2x faster"),
    }
    for text, (values, expected) in cases.items():
        assert sc.fill(text, values) == expected, text
    for written in ("速度 5.3 m/s", "vitesse_é 5.3 m/s", "at. 5.3 m/s"):  # (and they read back)
        assert [sp.text for sp in sc.scan(written) if sp.is_quantity] == ["5.3"], written
    # A placeholder left unwritten (NaN) needs no blank, and none comes before one.
    assert sc.fill(f"speed{NUMBER_TOKEN} m/s", [math.nan]) == f"speed{NUMBER_TOKEN} m/s"
    # The written text reads back as the same quantity of the same kind and label.
    filled = sc.fill(f"Leader: gap{NUMBER_TOKEN} m, speed{NUMBER_TOKEN}", [12.5, -1.5])
    assert filled == "Leader: gap 12.5 m, speed -1.5"
    spans = [sp for sp in sc.scan(filled) if sp.is_quantity]
    placeholder = sc.placeholder_spans(f"Leader: gap{NUMBER_TOKEN} m, speed{NUMBER_TOKEN}")
    assert [sp.value for sp in spans] == [12.5, -1.5]
    assert [(sp.kind, sp.label) for sp in spans] == [(sp.kind, sp.label) for sp in placeholder]


def test_no_conversion_by_default():
    assert replace_numbers("speed 36 km/h")[1] == [36.0]


@pytest.mark.parametrize("method", ["zscore", "minmax", "symlog"])
def test_normalization_round_trip(method):
    train = [f"speed {v} m/s, heading {3 * v} deg" for v in range(1, 20)]
    sc = NumberScanner(NumberTextConfig(normalization=method))
    stats = sc.fit_normalization(train)
    if method != "symlog":
        assert stats["speed"]["mean"] == pytest.approx(10.0) and stats["angle"]["max"] == 57.0
    text, values, spans = sc.replace("speed 12.25 m/s, heading 33.5 deg")
    if method == "zscore":
        assert values[0] == pytest.approx((12.25 - 10.0) / stats["speed"]["std"])
    elif method == "minmax":
        assert values[1] == pytest.approx((33.5 - 3.0) / 54.0)
    else:
        assert values[0] == pytest.approx(math.log1p(12.25))
    assert sc.fill(text, values) == "speed 12.25 m/s, heading 33.5 deg"


def test_config_round_trips_through_dict_and_rejects_unknown():
    cfg = NumberTextConfig(convert_units=True, normalization="zscore", precision={"speed": 3})
    assert NumberTextConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ValueError, match="unknown keys \\['bogus'\\]"):
        NumberTextConfig.from_dict({"bogus": 1})
    with pytest.raises(ValueError, match="normalization='l2'"):
        NumberTextConfig(normalization="l2")


def test_rules_are_configurable():
    assert [s.is_quantity for s in extract_numbers("5 vehicles", {"keep_counts": False})] == [True]
    assert [s.reason for s in extract_numbers("3 drones", {"count_nouns": ["drone"]})] == ["count"]
    sc = NumberScanner({"extra_units": {"knots": ["speed", 0.514444]}, "convert_units": True})
    assert sc.replace("speed 10 knots")[1] == pytest.approx([5.14444])


@pytest.mark.parametrize(
    ("value", "decimals", "expected"),
    [
        (8.0, 2, "8"),
        (10.5, 2, "10.5"),
        (10.499999, 2, "10.5"),
        (-0.001, 2, "0"),
        (3.14159, 3, "3.142"),
        (-2.5, 0, "-2"),
    ],
)
def test_format_number(value, decimals, expected):
    assert format_number(value, decimals) == expected


def test_format_number_rejects_non_finite():
    with pytest.raises(ValueError, match="nan"):
        format_number(float("nan"))


def test_text_arm_writes_numbers_as_decode_would():
    sc = NumberScanner()
    text, values, _ = sc.replace("speed 3.14159 m/s, 5 vehicles, gap 2.000 m", to_placeholder=False)
    assert (text, values) == ("speed 3.14 m/s, 5 vehicles, gap 2 m", [])


def test_placeholder_kinds_match_extraction_kinds():
    raw = "speed 5 m/s, steering -0.1, at (1, 2), gap 3 m, 4 cars, throttle 0.2"
    sc = NumberScanner()
    text, _, spans = sc.replace(raw)
    assert [(s.kind, s.unit, s.pair_index) for s in sc.placeholder_spans(text)] == [
        (s.kind, s.unit, s.pair_index) for s in spans
    ]


@pytest.mark.parametrize(
    "text, kinds",
    [
        ("speed,12.3", ["speed"]),
        ("gap;5", ["distance"]),
        ("heading\n5", ["angle"]),
        ("heading\n-5", ["angle"]),
        ("Speed:\n12.5\nGap:\n40", ["speed", "distance"]),
        ("speed. 5", ["scalar"]),  # a boundary that no number follows directly still ends the clause
        ("speed,,5", ["scalar"]),
    ],
)
def test_punctuation_right_before_a_number_is_no_clause_boundary_in_either_form(text, kinds):
    """Punctuation followed by a digit was no boundary in raw text but one before the `<` of `<number_token>`, so
    a keyword's kind held at encoding and was lost at decoding (the value de-normalised as a scalar)."""
    sc = NumberScanner()
    placeholder, _, spans = sc.replace(text)
    assert [sp.kind for sp in spans] == kinds
    assert [sp.kind for sp in sc.placeholder_spans(placeholder)] == kinds


@pytest.mark.parametrize(
    "text, read",
    [
        ("gap 10m-15m", [(10.0, "distance", "m"), (15.0, "distance", "m")]),
        ("offset 0.5m-0.2m", [(0.5, "distance", "m"), (0.2, "distance", "m")]),
        ("speed 30 km/h-50 km/h", [(30.0, "speed", "km/h"), (50.0, "speed", "km/h")]),
        ("throttle 50%-60%", [(50.0, "ratio", "%"), (60.0, "ratio", "%")]),
        ("heading 5°-10°", [(5.0, "angle", "°"), (10.0, "angle", "°")]),
        # The first endpoint takes the shared unit (it had kept none).
        ("speed 10-15 m/s", [(10.0, "speed", "m/s"), (15.0, "speed", "m/s")]),
        ("gap 5 m, offset -0.5 m", [(5.0, "distance", "m"), (-0.5, "distance", "m")]),  # a sign after a blank
        # A "+" after a letter cannot be a sign: "km/h" stays the unit (it had been refused, and "km" read as one).
        ("1 km/h+0.25", [(1.0, "speed", "km/h"), (0.25, "scalar", "")]),
        # A "+" that is the next number's sign still refuses a unit ending in a symbol (raw and placeholder agree).
        ("5 %+3", [(5.0, "scalar", ""), (3.0, "scalar", "")]),
        # Only after a number's unit: a bare "%" or "°" before a signed number keeps its sign.
        ("Humidity %-3", [(-3.0, "scalar", "")]),
        ("heading change °-12.5", [(-12.5, "angle", "")]),
        ("Steering: -2.5°-3°", [(-2.5, "angle", "°"), (3.0, "angle", "°")]),
    ],
)
def test_a_hyphen_between_two_numbers_with_units_is_a_range(text, read):
    """docs/processor.md §1: a hyphen after a digit is a range, not a sign; after a unit too. The first unit had
    been refused before "-15" ("10m" stayed text as an identifier, "30 km/h" read as 30 km) and "-60%" read as -60."""
    sc = NumberScanner()
    spans = [sp for sp in sc.scan(text) if sp.is_quantity]
    assert [(sp.value, sp.kind, sp.unit) for sp in spans] == read
    placeholder, _, _ = sc.replace(text)
    assert [(sp.kind, sp.unit) for sp in sc.placeholder_spans(placeholder)] == [(k, u) for _, k, u in read]


@pytest.mark.parametrize(
    "kwargs, error, match",
    [
        # Before, each was taken: a word list read letter by letter, "no" as true, and a bad precision failing only
        # when a number was written (or when the processor was built, with an unrelated TypeError).
        (dict(count_nouns="drone"), ValueError, "count_nouns must be a list of strings, got 'drone'"),
        (dict(count_nouns=None), ValueError, "count_nouns must be a list of strings, got None"),
        (dict(keep_counts="no"), ValueError, "keep_counts must be True or False, got 'no'"),
        (
            dict(precision={"speed": -1}),
            ValueError,
            r"precision\['speed'\] must be a whole number of decimals >= 0",
        ),
        (dict(precision={"speed": "two"}), ValueError, r"precision\['speed'\] must be .* got 'two'"),
        (dict(default_precision=True), ValueError, "default_precision must be a whole number"),
        (
            dict(kind_keywords={"speed": "fast"}),
            ValueError,
            r"kind_keywords\['speed'\] must be a list of strings",
        ),
        (dict(kind_keywords=None), ValueError, "kind_keywords must be a dict, got None"),
        (dict(extra_units={"knots": ["warp", 0.5]}), ValueError, r"extra_units\['knots'\] has kind 'warp'"),
    ],
)
def test_config_refuses_values_of_the_wrong_type(kwargs, error, match):
    with pytest.raises(error, match=match):
        NumberTextConfig(**kwargs)


@pytest.mark.parametrize(
    "text, kind, unit, canonical",
    [
        ("5 km/hr", "speed", "km/hr", 5 / 3.6),
        ("5 km per hour", "speed", "km per hour", 5 / 3.6),
        ("5 kmph", "speed", "kmph", 5 / 3.6),
        ("5 km/s", "speed", "km/s", 5000.0),
        ("5 m/sec", "speed", "m/sec", 5.0),
        ("5 meters/second", "speed", "meters/second", 5.0),
        ("5 cm/s", "speed", "cm/s", 0.05),
        ("5 ft/s", "speed", "ft/s", 5 * 0.3048),
        ("5 ms-1", "speed", "ms-1", 5.0),
        ("5 rad/sec", "angular_speed", "rad/sec", 5 * 180 / math.pi),
        ("5 deg/sec", "angular_speed", "deg/sec", 5.0),
        ("5 °/s", "angular_speed", "°/s", 5.0),
        ("5 m/s/s", "acceleration", "m/s/s", 5.0),
        ("5 ms-2", "acceleration", "ms-2", 5.0),
        ("5 m/sec^2", "acceleration", "m/sec^2", 5.0),
        # A compound unit not in the table is no unit (it was its first part: "km" -> 5000 m).
        ("5 km/l", "scalar", "", 5.0),
        ("5 ms-10 ms", "time", "ms", 0.005),  # a range of milliseconds, not "ms-1"
    ],
)
def test_compound_units_are_not_read_by_their_prefix(text, kind, unit, canonical):
    """docs/processor.md §2: a unit "is not the start of a longer word". "5 km/hr", "5 km/s" and "5 km per hour"
    had read as 5 km (5000 m with convert_units), "5 m/sec", "5 cm/s", "5 ft/s" as distances, "5 rad/sec" as an
    angle, "5 m/s/s" as a speed and "5 ms-1" as 0.005 s."""
    sc = NumberScanner(NumberTextConfig(convert_units=True))
    sp = sc.scan(text)[0]
    assert (sp.is_quantity, sp.kind, sp.unit) == (True, kind, unit)
    assert sc.to_canonical(sp.value, sp.unit) == pytest.approx(canonical)
    placeholder, values, _ = sc.replace(text)
    assert [s.kind for s in sc.placeholder_spans(placeholder)][:1] == [kind]


@pytest.mark.parametrize(
    "text, kind, unit, canonical",
    [
        ("Duration: 2 hours", "time", "hours", 7200.0),
        ("wait 1.5 h", "time", "h", 5400.0),
        ("3 hrs", "time", "hrs", 10800.0),
        ("1 hr", "time", "hr", 3600.0),
        ("1 hour", "time", "hour", 3600.0),
        ("2 mins", "time", "mins", 120.0),
        ("1 minute", "time", "minute", 60.0),
        ("2 min", "time", "min", 120.0),
        ("Speed: 50 kmph", "speed", "kmph", 50 / 3.6),
        ("50 KM/H", "speed", "KM/H", 50 / 3.6),
        ("50 Km/h", "speed", "Km/h", 50 / 3.6),
        ("50 KPH", "speed", "KPH", 50 / 3.6),
        ("50 MPH", "speed", "MPH", 50 * 0.44704),
        ("5 meter per second", "speed", "meter per second", 5.0),
        ("2 kilometres", "distance", "kilometres", 2000.0),
        ("2 kilometers", "distance", "kilometers", 2000.0),
        ("1 kilometer", "distance", "kilometer", 1000.0),
        ("2 kms", "distance", "kms", 2000.0),
        ("5 mm", "distance", "mm", 0.005),
        ("2 miles", "distance", "miles", 2 * 1609.344),
        ("2 mi", "distance", "mi", 2 * 1609.344),
        ("1 foot", "distance", "foot", 0.3048),
        ("Speed: 12 m/min", "speed", "m/min", 0.2),
        ("Speed: 90 km/hour", "speed", "km/hour", 25.0),
    ],
)
def test_common_units(text, kind, unit, canonical):
    """Hours, minutes, kmph, upper-case km/h and mph, kilometres, mm and miles had been no units: "Duration: 2
    hours" read as 2 s (the keyword's kind, no unit to convert) and "Speed: 50 kmph" was fed as 50 m/s."""
    sc = NumberScanner(NumberTextConfig(convert_units=True))
    (sp,) = [s for s in sc.scan(text) if s.is_quantity]
    assert (sp.kind, sp.unit) == (kind, unit)
    assert sc.to_canonical(sp.value, sp.unit) == pytest.approx(canonical)


def test_km_per_hours_and_worded_speeds_are_units():
    """ "km/hours" and "km/hrs" had been no unit (a unit-less scalar: 90 fed as 90, not 25 m/s with convert_units, and
    no speed kind); the worded speeds are in the table too, every case of a rate's unit reads, and the placeholder text
    keeps the kind."""
    sc = NumberScanner(NumberTextConfig(convert_units=True))
    for text, unit, canonical in [
        ("Cruising at 90 km/hours.", "km/hours", 25.0),
        ("Cruising at 90 km/hrs.", "km/hrs", 25.0),
        ("Cruising at 90 KM/HRS.", "KM/HRS", 25.0),
        ("Cruising at 90 Km/Hours.", "Km/Hours", 25.0),
        ("Cruising at 90 kilometers per hour.", "kilometers per hour", 25.0),
        ("Cruising at 90 kilometres per hour.", "kilometres per hour", 25.0),
        ("Cruising at 4 meters per second.", "meters per second", 4.0),
        ("Cruising at 4 metres per second.", "metres per second", 4.0),
    ]:
        (sp,) = sc.scan(text)
        assert (sp.is_quantity, sp.kind, sp.unit) == (True, "speed", unit), text
        assert sc.to_canonical(sp.value, sp.unit) == pytest.approx(canonical), text
        placeholder, values, _ = sc.replace(text)
        assert values == pytest.approx([canonical]), text
        assert [p.kind for p in sc.placeholder_spans(placeholder)] == ["speed"], text
        assert sc.fill(placeholder, values) == text
    assert UNITS["km/hours"] == UNITS["km/hrs"] == UNITS["km/h"]
    # "hrs" alone stays a time.
    assert [(s.kind, s.unit) for s in sc.scan("2 hrs")] == [("time", "hrs")]


@pytest.mark.parametrize(
    "text, kind, canonical",
    [
        ("90 KM/h", "speed", 25.0),
        ("90 km/H", "speed", 25.0),
        ("50 Kph", "speed", 50 / 3.6),
        ("5 M/S", "speed", 5.0),
        ("5 Mps", "speed", 5.0),
        ("2 M/S^2", "acceleration", 2.0),
        ("10 DEG/S", "angular_speed", 10.0),
    ],
)
def test_rate_units_are_read_in_any_case(text, kind, canonical):
    """Only some upper-case spellings of the speed units were listed ("KM/H", "Km/h" but not "KM/h", "Kph"); a
    rate's unit (speed, acceleration, angular speed) is now read in any case, and decode writes it back as written."""
    sc = NumberScanner(NumberTextConfig(convert_units=True))
    (sp,) = sc.scan(text)
    assert (sp.kind, sp.unit) == (kind, text.split(" ", 1)[1])
    assert sc.to_canonical(sp.value, sp.unit) == pytest.approx(canonical)
    placeholder, values, _ = sc.replace(text)
    assert values == pytest.approx([canonical]) and sc.fill(placeholder, values) == text


def test_other_units_and_unlisted_compounds_have_no_unit():
    """Upper-case spellings of the other units are words or prefixes too often ("M" mega, "MIN" a minimum), and a
    compound not in the table is no unit (not its first part): "1.5 deg/s2" is not 1.5 deg/s."""
    sc = NumberScanner()
    for text in ("5 Km", "5 MIN", "3 M", "10 S", "1.5 deg/s2", "80 s/lap", "5 km/l"):
        (sp,) = sc.scan(text)
        assert (sp.is_quantity, sp.unit, sp.kind) == (True, "", "scalar"), text


@pytest.mark.parametrize(
    "text",
    [
        "1.5 deg/s^2",
        "1.5 deg/s²",
        "1.5 rad/s^2",
        "1.5 °/s²",
        "1.5 degrees/s^2",
        "1.5 DEG/S^2",
        "1.5 deg/s ^ 2",
        "5 s^2",
        "5 s^-1",
        "5 m²",
        "5 m^2",
        "5 km²",
        "5 m/s^3",
        "5 m/s³",
        "1 s⁻¹",
    ],
)
def test_a_unit_raised_to_a_power_not_in_the_table_is_no_unit(text):
    """A unit followed by an exponent that is not itself a table unit is not that unit: "1.5 deg/s^2" and
    "1.5 deg/s²" (an angular acceleration; no such kind) had read as 1.5 deg/s, an angular speed, "5 s^2" as a
    time, "5 m²" as a distance, "5 m/s^3" as a speed; with `^` the exponent's digits had been a second number
    ("<number_token> deg/s^<number_token>"). The number is now a unit-less one (a scalar here, no keyword), as
    after any word not in the table, and the exponent stays text, in raw and in placeholder text."""
    sc = NumberScanner(NumberTextConfig(convert_units=True))
    (sp,) = sc.scan(text)
    assert (sp.is_quantity, sp.kind, sp.unit, sp.unit_end) == (True, "scalar", "", sp.end)
    assert sp.value == float(text.split()[0])
    placeholder, values, _ = sc.replace(text)
    assert placeholder == NUMBER_TOKEN + text[sp.end :] and values == [sp.value]
    assert [(p.kind, p.unit) for p in sc.placeholder_spans(placeholder)] == [("scalar", "")]
    assert sc.fill(placeholder, values) == text


def test_exponent_digits_are_no_numbers_and_squared_table_units_still_read():
    """The digits of an exponent (right after `^`, after one blank and / or a sign) are not numbers: "x^2 = 4" had
    read 2 and 4, "2^+3 m" a 3 m (the base, 2, is a number; a power of ten, "10^+3 m", is one number,
    `test_a_power_of_ten_is_one_number`); a superscript never was a digit. The table's squared
    units keep their kind, and a keyword gives a unit-less number its kind, as to any ("Yaw: 1.5 deg/s^2" is an
    angle by "yaw", no angular speed)."""
    sc = NumberScanner()
    powers = "x^2 = 4, y ^ 3, z^-1, w ^ -2.5, 2^10 steps, 2^+3 m, v²"
    assert [sp.text for sp in sc.scan(powers)] == ["4", "2", "2"]
    text = "Acceleration: 0.3 m/s^2, -0.2 m/s², 0.1 m/s2, 2 M/S^2, 1 ms^-2, 1 m/sec^2. Yaw: 1.5 deg/s^2, 2 deg/s."
    assert [(sp.text, sp.kind, sp.unit) for sp in sc.scan(text)] == [
        ("0.3", "acceleration", "m/s^2"),
        ("-0.2", "acceleration", "m/s²"),
        ("0.1", "acceleration", "m/s2"),
        ("2", "acceleration", "M/S^2"),
        ("1", "acceleration", "ms^-2"),
        ("1", "acceleration", "m/sec^2"),
        ("1.5", "angle", ""),
        ("2", "angular_speed", "deg/s"),
    ]
    placeholder, values, _ = sc.replace(text)
    assert placeholder.count(NUMBER_TOKEN) == 8 and "deg/s^2" in placeholder
    assert [sp.kind for sp in sc.placeholder_spans(placeholder)] == [sp.kind for sp in sc.scan(text)]
    assert sc.fill(placeholder, values) == text
    # Glued to the number, a unit raised to a power leaves a unit-less quantity, as with a blank between
    # (`test_a_number_glued_to_a_unit_raised_to_a_power_is_a_unit_less_quantity`); an unknown word is an identifier.
    assert [(sp.text, sp.reason, sp.unit) for sp in sc.scan("5m² 5m^2 5kW 5m/s^2")] == [
        ("5", "quantity", ""),
        ("5", "quantity", ""),
        ("5", "identifier", ""),
        ("5", "quantity", "m/s^2"),
    ]


def _reads(sc, text):
    return [(sp.text, sp.reason, sp.unit, sp.kind) for sp in sc.scan(text)]


def _round_trips(sc, text):
    """Placeholder text reads as the raw text does (kinds, units) and fills back to it."""
    placeholder, values, _ = sc.replace(text)
    raw = [(sp.kind, sp.unit) for sp in sc.scan(text) if sp.is_quantity]
    assert [(sp.kind, sp.unit) for sp in sc.placeholder_spans(placeholder)] == raw, text
    assert sc.fill(placeholder, values) == text


@pytest.mark.parametrize(
    ("text", "unit", "kind"),
    [
        ("Accel: 2 m/s^2 ^ rising", "m/s^2", "acceleration"),
        ("decel 3 m/s^2^", "m/s^2", "acceleration"),
        ("a 2.5 ms^-2 ^", "ms^-2", "acceleration"),
        ("a 2 m/s² ^ 2", "m/s²", "acceleration"),
        ("a 2 m/s2²", "m/s2", "acceleration"),
        ("gap 12 m ^ closing", "m", "distance"),
        ("gap 12 m^ ahead", "m", "distance"),
        ("limit 30 km/h¹", "km/h", "speed"),
        ("limit 30 km/h¹⁰", "km/h", "speed"),
        ("share 5 %^2", "%", "ratio"),
    ],
)
def test_a_caret_or_superscript_that_is_no_power_leaves_the_unit(text, unit, kind):
    """Only an exponent refuses a unit: a caret, one blank or none on each side (not both), a sign, then a digit,
    or a superscript power. A caret before a word, or at the end ("2 m/s^2 ^ rising", "3 m/s^2^", a pandoc
    superscript), had removed the unit, and so had any `^` after a unit that already ends in its power ("ms^-2",
    "m/s²"); a footnote mark ("30 km/h¹", a first power is never written) had turned the speed into a scalar, fed
    unconverted with `convert_units`. A caret after `%` or `°` is no exponent's (`_ITEM_RE`: its digits are a
    number)."""
    sc = NumberScanner()
    sp = sc.scan(text)[0]
    assert (sp.is_quantity, sp.unit, sp.kind) == (True, unit, kind)
    _round_trips(sc, text)
    if text.startswith("limit"):
        (conv,) = NumberScanner(NumberTextConfig(convert_units=True)).replace(text)[1]
        assert conv == pytest.approx(30 / 3.6)


@pytest.mark.parametrize(
    ("text", "reads"),
    [
        ("speed ^ 5 km/h", [("5", "km/h", "speed")]),
        ("speed ^ -5 km/h", [("-5", "km/h", "speed")]),
        ("speed ^5 km/h", [("5", "km/h", "speed")]),
        ("speed^ 5 km/h", [("5", "km/h", "speed")]),
        ("gap^12 m", [("12", "m", "distance")]),
        ("gap^-2.5m", [("-2.5", "m", "distance")]),
        ("gap ^-2 m", [("-2", "m", "distance")]),
        ("(a+b)^2 m", [("2", "m", "distance")]),
        ("12 m^5 km/h", [("12", "m", "distance"), ("5", "km/h", "speed")]),
        ("12 m ^5 km/h", [("12", "m", "distance"), ("5", "km/h", "speed")]),
        ("2 m/s^2 s", [("2", "m/s^2", "acceleration")]),
        ("gain 2^3 m, 110^2 m", [("2", "", "scalar"), ("110", "", "scalar")]),
        ("2 ^ 3 m", [("2", "", "scalar"), ("3", "m", "distance")]),
        ("^5 m ahead", [("5", "m", "distance")]),
        ("gain: ^5 m", [("5", "m", "distance")]),
        ("gain ^ 5 m", [("5", "m", "distance")]),
        ("12 m ^ 5 km/h", [("12", "m", "distance"), ("5", "km/h", "speed")]),
        (
            "x^2 + x ^2 + x^ 2 + x ^ 2 + (a+b)^2 + [a]^-2 + {a} ^ 3 + 2^-3 + 1.5 deg/s ^ 2",
            [("2", "", "scalar"), ("1.5", "", "scalar")],
        ),
    ],
)
def test_a_caret_is_an_exponent_only_after_a_word_or_a_closing_bracket(text, reads):
    """A caret is an exponent's after a word character or `)` `]` `}` (one blank between or none), and its number
    is text; after anything else ("^5 m ahead", "gain: ^5 m") it is an arrow or a mark, and so is a caret before a
    number with a unit ("speed ^5 km/h", "gap^12 m", "speed ^ 5 km/h": an exponent has no unit), unless it is glued
    to a number or one blank away ("2^3 m", a power of 2; "2 ^ 3 m" is a mark). Those numbers had been lost, "^5" and
    "^12" until now, and a unit before such a caret ("12 m^5 km/h") had been refused as raised to a power."""
    sc = NumberScanner()
    assert [(sp.text, sp.unit, sp.kind) for sp in sc.scan(text) if sp.is_quantity] == reads
    _round_trips(sc, text)


@pytest.mark.parametrize(
    ("text", "written", "e_notation"),
    [
        ("gap 10^-3 m", "10^-3", "1e-3"),
        ("gap 10^3 m", "10^3", "1e3"),
        ("gap 10^+3 m", "10^+3", "1e+3"),
        ("gap 10^{-3} m", "10^{-3}", "1e-3"),
        ("gap 10^−3 m", "10^−3", "1e-3"),
        ("gap -10^2 m", "-10^2", "-1e2"),
        ("gap 2×10^-3 m", "2×10^-3", "2e-3"),
        ("gap 1.5 x 10^-2 km", "1.5 x 10^-2", "1.5e-2"),
        ("gap 3*10^2 m", "3*10^2", "3e2"),
        ("gap 2.5·10^{3}m", "2.5·10^{3}", "2.5e3"),
        ("speed 1.2 × 10^1 km/h", "1.2 × 10^1", "1.2e1"),
        ("N = 10^5", "10^5", "1e5"),
    ],
)
def test_a_power_of_ten_is_one_number(text, written, e_notation):
    """A power of ten written with a caret (glued), alone or after a mantissa and a times sign, is one number, read as
    its e-notation is ("10^-3 m" as "1e-3 m", 0.001 m): it had been the number 10 without a unit, its exponent text
    (and "2×10^-3 m" the numbers 2 and 10)."""
    sc = NumberScanner(NumberTextConfig(convert_units=True))
    (sp,) = sc.scan(text)
    (ref,) = sc.scan(text.replace(written, e_notation))
    assert (sp.text, sp.end) == (written, sp.start + len(written))
    assert (sp.value, sp.reason, sp.kind, sp.unit) == (ref.value, "quantity", ref.kind, ref.unit)
    assert ref.unit or text.startswith("N")
    placeholder, values, _ = sc.replace(text)
    assert placeholder == text.replace(written, NUMBER_TOKEN)
    assert values == sc.replace(text.replace(written, e_notation))[1]
    assert [(p.kind, p.unit) for p in sc.placeholder_spans(placeholder)] == [(sp.kind, sp.unit)]


@pytest.mark.parametrize(
    ("text", "reads"),
    [
        ("2^10 steps", [("2", "")]),
        ("110^2 m", [("110", "")]),
        ("10^3.5 m", [("10", "")]),
        ("10^2^3 m", [("10", "")]),
        ("1e3×10^2 m", [("1e3", ""), ("10^2", "m")]),
        ("lane 10^2", []),
    ],
)
def test_what_is_no_power_of_ten(text, reads):
    """Another base, a decimal exponent, a tower or a mantissa with an exponent of its own is no power of ten: the
    base (or the mantissa) is a number and the exponent text, as before; an identifier prefix keeps it text."""
    sc = NumberScanner()
    assert [(sp.text, sp.unit) for sp in sc.scan(text) if sp.is_quantity] == reads


def test_a_number_written_after_an_exponent_caret_gets_no_blank():
    """`splice_numbers` writes a number after a caret as it is: a blank after the caret would not make it read back
    ("x^ 5" is an exponent too), and one before it as well would rewrite the text around the number (which
    `splice_numbers` never touches) and turn a power into a separate number. The scanner makes no placeholder of an
    exponent, so only a generated or pre-placeholdered one is there: its value is written, and it reads back as text.
    A caret with blanks on both sides before a number with a unit is no exponent's, and reads back."""
    sc = NumberScanner()
    for text, filled, back in [
        ("x^<number_token>", "x^5", []),
        ("m^-<number_token>", "m^-5", []),
        ("x ^ <number_token>", "x ^ 5", []),
        ("(a+b)^<number_token>", "(a+b)^5", []),
        ("gain ^ <number_token> m", "gain ^ 5 m", ["5"]),
        ("gain^<number_token> m", "gain^5 m", ["5"]),
        ("gain ^-<number_token> km/h", "gain ^-5 km/h", ["-5"]),
        ("^<number_token> m ahead", "^5 m ahead", ["5"]),
    ]:
        assert len(sc.placeholder_spans(text)) == 1
        assert sc.fill(text, [5.0]) == filled
        assert [sp.text for sp in sc.scan(filled) if sp.is_quantity] == back, text


@pytest.mark.parametrize(
    ("glued", "spaced"),
    [
        ("jerk 0.5m/s^3", "jerk 0.5 m/s^3"),
        ("yaw acc 0.3rad/s²", "yaw acc 0.3 rad/s²"),
        ("area 20m²", "area 20 m²"),
        ("area 20m^2", "area 20 m^2"),
        ("rate 1s⁻¹", "rate 1 s⁻¹"),
        ("5s ^ 2", "5 s ^ 2"),
    ],
)
def test_a_number_glued_to_a_unit_raised_to_a_power_is_a_unit_less_quantity(glued, spaced):
    """ "0.5m/s^3", "20m²" read as "0.5 m/s^3", "20 m²": a unit-less quantity, its kind by keyword or scalar (they
    had been identifiers, text, where the spaced forms were quantities)."""
    sc = NumberScanner()
    ((_, reason, unit, kind),) = _reads(sc, glued)
    assert (reason, unit, kind) == _reads(sc, spaced)[0][1:] and reason == "quantity" and unit == ""
    _round_trips(sc, glued)
    # An unknown word stays an identifier, and a unit that is a power of the table reads.
    assert _reads(sc, "5kW^2")[0][1] == "identifier"
    assert _reads(sc, "5m/s^2")[0][2] == "m/s^2"


@pytest.mark.parametrize(
    ("text", "unit", "kind"),
    [
        ("v = 5 ms⁻¹", "ms⁻¹", "speed"),
        ("v = 5 m s⁻¹", "m s⁻¹", "speed"),
        ("v = 5 m s^-1", "m s^-1", "speed"),
        ("v = 5 m·s⁻¹", "m·s⁻¹", "speed"),
        ("v = 5 MS⁻¹", "MS⁻¹", "speed"),
        ("a = -2 ms⁻²", "ms⁻²", "acceleration"),
        ("a = -2 m s⁻²", "m s⁻²", "acceleration"),
        ("a = -2 m s^-2", "m s^-2", "acceleration"),
        ("a = -2 m·s⁻²", "m·s⁻²", "acceleration"),
        ("v = 9.8 ms^−1", "ms^−1", "speed"),
        ("v = 9.8 MS^−1", "MS^−1", "speed"),
        ("v = 9.8 m s^−1", "m s^−1", "speed"),
        ("a = 2 ms^−2", "ms^−2", "acceleration"),
        ("a = 2 m s^−2", "m s^−2", "acceleration"),
    ],
)
def test_typeset_si_speed_and_acceleration_units(text, unit, kind):
    """The typeset SI spellings read as speeds and accelerations (factor 1): "5 ms⁻¹" had read as 5 milliseconds,
    "5 m s⁻¹" and "5 m s^-1" as 5 m (with a second number, -1). A typeset minus (U+2212) in a caret exponent is the
    `-` of the table's spelling: "9.8 ms^−1" had been a unit-less 9.8, "2 m s^−2" 2 m."""
    sc = NumberScanner(NumberTextConfig(convert_units=True))
    (sp,) = sc.scan(text)
    assert (sp.unit, sp.kind) == (unit, kind)
    assert sc.replace(text)[1] == [sp.value]
    _round_trips(NumberScanner(), text)


@pytest.mark.parametrize(
    ("text", "unit", "kind"),
    [
        ("a = 2 m/s^{2}", "m/s^{2}", "acceleration"),
        ("a = 2 M/S^{2}", "M/S^{2}", "acceleration"),
        ("a = 5 m/sec^{2}", "m/sec^{2}", "acceleration"),
        ("a = 9.8 m s^{-2}", "m s^{-2}", "acceleration"),
        ("a = 9.8 ms^{−2}", "ms^{−2}", "acceleration"),
        ("v = 9.8 ms^{-1}", "ms^{-1}", "speed"),
        ("v = 5 m s^{−1}", "m s^{−1}", "speed"),
    ],
)
def test_a_unit_exponent_in_braces_is_its_caret_exponent(text, unit, kind):
    """LaTeX writes a unit's exponent in braces: "2 m/s^{2}" had read as 2 m/s and a second number, 2, and "9.8 m
    s^{-2}" as 9.8 m and -2."""
    sc = NumberScanner(NumberTextConfig(convert_units=True))
    (sp,) = sc.scan(text)
    assert (sp.unit, sp.kind) == (unit, kind)
    assert sc.replace(text)[1] == [sp.value]
    _round_trips(NumberScanner(), text)


@pytest.mark.parametrize(
    ("text", "reads"),
    [
        ("x^{2} + y ^{3} + (a+b)^{2} + z^{-1} + w^{−2.5} = 4", [("4", "", "quantity")]),
        ("jerk 5 s^{2}", [("5", "", "quantity")]),
        ("yaw 1.5 deg/s^{2}", [("1.5", "", "quantity")]),
        ("area 5m^{2}", [("5", "", "quantity")]),
        ("5 m^{-1}", [("5", "", "quantity")]),
    ],
)
def test_an_exponent_in_braces_is_a_power(text, reads):
    """An exponent in braces ("x^{2}", LaTeX) is a power as "x^2" is: its digits had been a number, and a unit before
    it had stayed the number's ("1.5 deg/s^{2}" an angular speed in deg/s, "5m^{2}" an identifier)."""
    sc = NumberScanner()
    assert [(sp.text, sp.unit, sp.reason) for sp in sc.scan(text)] == reads
    _round_trips(sc, text)


@pytest.mark.parametrize(
    ("text", "unit", "factor"),
    [
        ("yaw rate 0.1 rad s⁻¹", "rad s⁻¹", 180 / math.pi),
        ("yaw rate 0.1 rad s^-1", "rad s^-1", 180 / math.pi),
        ("yaw rate 0.1 rad s^−1", "rad s^−1", 180 / math.pi),
        ("yaw rate 0.1 rad s^{-1}", "rad s^{-1}", 180 / math.pi),
        ("yaw rate 0.1 rad·s⁻¹", "rad·s⁻¹", 180 / math.pi),
        ("yaw rate 0.1 deg s⁻¹", "deg s⁻¹", 1.0),
        ("yaw rate 0.1 deg s^-1", "deg s^-1", 1.0),
        ("yaw rate 0.1 deg·s⁻¹", "deg·s⁻¹", 1.0),
    ],
)
def test_typeset_si_angular_speed_units(text, unit, factor):
    """rad/s and deg/s in typeset SI: "0.1 rad s⁻¹" had read as an angle of 0.1 rad (and "0.1 rad s^-1" as that and a
    second number, -1), converted to degrees, not degrees per second."""
    sc = NumberScanner(NumberTextConfig(convert_units=True))
    (sp,) = sc.scan(text)
    assert (sp.unit, sp.kind) == (unit, "angular_speed")
    assert sc.replace(text)[1] == [0.1 * factor]
    _round_trips(NumberScanner(), text)


@pytest.mark.parametrize(
    ("text", "reads"),
    [
        ("limit 30 km/h² (see note 2)", [("30", "", "quantity"), ("2", "", "quantity")]),
        ("gap 10⁻³ m", [("10", "", "quantity")]),
        ("gap 10³ m", [("10", "", "identifier")]),
        ("x^{ 2}", [("2", "", "quantity")]),
    ],
)
def test_the_documented_limits_of_powers(text, reads):
    """docs/processor.md, Known limits: a superscript other than `¹` is a power also where it marks a footnote, a power
    of ten in superscripts is no number of its own, a blank inside an exponent's braces makes it none."""
    spans = NumberScanner().scan(text)
    assert [(sp.text, sp.unit, sp.reason) for sp in spans] == reads
    assert all(sp.pair_index == -1 for sp in spans)


@pytest.mark.parametrize(
    ("text", "members"),
    [
        ("at (10^3, 2)", ["10^3", "2"]),
        ("at (2x10^3, -10^-1)", ["2x10^3", "-10^-1"]),
        ("at [1.5 × 10^{2}, 3]", ["1.5 × 10^{2}", "3"]),
        ("at (10^3,10^-2)", ["10^3", "10^-2"]),
        ("at (-10^{-2} m, 3 m)", ["-10^{-2}", "3"]),
    ],
)
def test_a_power_of_ten_is_a_pair_member(text, members):
    """A power of ten in brackets had been no pair member (scanner version 5): "(10^3, 2)" was two scalars while its
    placeholder text "(<number_token>, <number_token>)" is a pair, so its values, normalised as scalars at
    encoding, were de-normalised as coordinates at decoding ("(10^3, 2)" came back "(1, 0)" with scalar std 1000).
    Now a pair, as "(1e3, 2)" is."""
    cfg = NumberTextConfig(
        normalization="zscore",
        normalization_stats={"scalar": {"mean": 0.0, "std": 1000.0}, "coordinate": {"mean": 0.0, "std": 1.0}},
    )
    sc = NumberScanner(cfg)
    spans = sc.scan(text)
    assert [sp.text for sp in spans] == members
    assert [(sp.kind, sp.pair_index, sp.pair_role) for sp in spans] == [
        ("coordinate", 0, 0),
        ("coordinate", 0, 1),
    ]
    placeholder, values, _ = sc.replace(text)
    assert [(sp.kind, sp.pair_index) for sp in sc.placeholder_spans(placeholder)] == [("coordinate", 0)] * 2
    assert [
        sc.read_value(v, sp) for v, sp in zip(values, sc.placeholder_spans(placeholder))
    ] == pytest.approx([sp.value for sp in spans])


@pytest.mark.parametrize("text", ["at (2^3, 5)", "at (110^2, 3)", "at (10^3.5, 2)", "at (10^2^3, 1)"])
def test_a_power_that_is_no_power_of_ten_makes_no_pair(text):
    """What `_power_of_ten` does not read as one number leaves the brackets no pair, as before."""
    assert all(sp.pair_index == -1 for sp in NumberScanner().scan(text))


def test_a_typeset_minus_in_an_extra_unit_is_its_minus():
    sc = NumberScanner(NumberTextConfig(convert_units=True, extra_units={"Hz^-1": ["time", 2.0]}))
    (sp,) = sc.scan("period 5 Hz^−1")
    assert (sp.unit, sp.kind, sc.replace("period 5 Hz^−1")[1]) == ("Hz^−1", "time", [10.0])


def test_min_mi_and_m_stay_apart():
    sc = NumberScanner()
    assert [sp.unit for sp in sc.scan("2 min, 2 mi, 2 m, 2 mm, 2 ms, 2 M")] == [
        "min",
        "mi",
        "m",
        "mm",
        "ms",
        "",
    ]


@pytest.mark.parametrize(
    "text, kind, unit, canonical",
    [
        ("Speed 30-50 km/h", "speed", "km/h", [30 / 3.6, 50 / 3.6]),
        ("Gap 1-2 km", "distance", "km", [1000.0, 2000.0]),
        ("Keep 1-2 km", "distance", "km", [1000.0, 2000.0]),
        ("Steering 0.1-0.2 rad", "angle", "rad", [0.1 * 180 / math.pi, 0.2 * 180 / math.pi]),
        ("Gap 3 to 5 km", "distance", "km", [3000.0, 5000.0]),
        ("Speed 30\u00b15 km/h", "speed", "km/h", [30 / 3.6, 5 / 3.6]),
        ("Speed 30\u201350 km/h", "speed", "km/h", [30 / 3.6, 50 / 3.6]),
        ("Speed 30 - 50 km/h", "speed", "km/h", [30 / 3.6, 50 / 3.6]),
        ("from -5 to -3 km/h", "speed", "km/h", [-5 / 3.6, -3 / 3.6]),
        ("10-20-30 km", "distance", "km", [10000.0, 20000.0, 30000.0]),
        # "+/-" is a range's connector glued to the number after it too (its "-" had been that number's sign).
        ("Speed 30+/-5 km/h", "speed", "km/h", [30 / 3.6, 5 / 3.6]),
        ("Speed 30 +/-5 km/h", "speed", "km/h", [30 / 3.6, 5 / 3.6]),
        ("Gap 1.5+/-0.2 km", "distance", "km", [1500.0, 200.0]),
        # (and with a typeset minus, read as "-" everywhere else: it had been the sign, and " +/− " no connector)
        ("Speed 30+/\u22125 km/h", "speed", "km/h", [30 / 3.6, 5 / 3.6]),
        ("Speed 30 +/\u2212 5 km/h", "speed", "km/h", [30 / 3.6, 5 / 3.6]),
        # "+-", as ASCII text writes "±" (its "-" had been the sign, and " +- " no connector)
        ("Speed 30+-5 km/h", "speed", "km/h", [30 / 3.6, 5 / 3.6]),
        ("Speed 30 +- 5 km/h", "speed", "km/h", [30 / 3.6, 5 / 3.6]),
        ("Gap 1.5+\u22120.2 km", "distance", "km", [1500.0, 200.0]),
    ],
)
def test_a_range_shares_its_unit(text, kind, unit, canonical):
    """docs/processor.md §1: "10-15 m/s" gives 10 and 15 m/s. The first endpoint had kept no unit: with
    convert_units "Speed 30-50 km/h" read [30.0, 13.89], "Gap 1-2 km" [1.0, 2000.0]; without, "Keep 1-2 km" made
    1 a scalar. Raw and placeholder text agree."""
    sc = NumberScanner(NumberTextConfig(convert_units=True))
    spans = [sp for sp in sc.scan(text) if sp.is_quantity]
    assert [(sp.kind, sp.unit) for sp in spans] == [(kind, unit)] * len(canonical)
    assert [sc.to_canonical(sp.value, sp.unit) for sp in spans] == pytest.approx(canonical)
    placeholder, values, _ = sc.replace(text)
    assert [(sp.kind, sp.unit) for sp in sc.placeholder_spans(placeholder)] == [(kind, unit)] * len(canonical)
    assert sc.fill(placeholder, values) == sc.replace(text, to_placeholder=False)[0]


@pytest.mark.parametrize("text", ["lane 2-3 m", "5-6 cars, 3 m", "(1, 2)-3 m", "speed 5; 3 m/s", "5 -3 m"])
def test_no_range_unit_without_a_connector_or_a_quantity(text):
    assert NumberScanner().scan(text)[0].unit == ""


@pytest.mark.parametrize(
    "text, kind, unit, canonical",
    [
        ("Speed history: 72, 75, 78 km/h.", "speed", "km/h", [20.0, 75 / 3.6, 78 / 3.6]),
        ("Ego speed history: 21.3, 21.6, 21.9 m/s.", "speed", "m/s", [21.3, 21.6, 21.9]),
        ("Gaps: 10, 20, 30 ft", "distance", "ft", [3.048, 6.096, 9.144]),
        ("Speeds 72 and 78 km/h", "speed", "km/h", [20.0, 78 / 3.6]),
        ("speed 5, 3 m/s", "speed", "m/s", [5.0, 3.0]),
        ("Gap 1, 2, or 3 km", "distance", "km", [1000.0, 2000.0, 3000.0]),
        ("Gap 1 or 2 km", "distance", "km", [1000.0, 2000.0]),
    ],
)
def test_a_list_shares_its_unit(text, kind, unit, canonical):
    """A list of unit-less quantities ended by one with a unit ("72, 75, 78 km/h", "72 and 78 km/h") takes that unit
    and its kind, as a range does. Before, only the last had it: with convert_units "Speed history: 72, 75, 78 km/h"
    read [72.0, 75.0, 21.67] (two in km/h beside one in m/s), and without, the middle numbers were scalars beside
    speeds (another normalisation group). Raw and placeholder text agree."""
    sc = NumberScanner(NumberTextConfig(convert_units=True))
    spans = [sp for sp in sc.scan(text) if sp.is_quantity]
    assert [(sp.kind, sp.unit) for sp in spans] == [(kind, unit)] * len(canonical)
    assert [sc.to_canonical(sp.value, sp.unit) for sp in spans] == pytest.approx(canonical)
    placeholder, values, _ = sc.replace(text)
    assert [(sp.kind, sp.unit) for sp in sc.placeholder_spans(placeholder)] == [(kind, unit)] * len(canonical)
    assert sc.fill(placeholder, values) == sc.replace(text, to_placeholder=False)[0]


@pytest.mark.parametrize(
    "text, first",
    [
        ("Speed 20, 30 m to the leader", ("speed", "")),  # a speed by its keyword is not a distance
        ("Heading 3, gap 30 m", ("angle", "")),  # a word between: two quantities, not a list
        ("5 cars, 3 m", ("", "")),  # a count is no quantity
        ("(1, 2), 3 m", ("coordinate", "")),  # nor does a pair join a list
        ("Speed 20 m/s, 30 m", ("speed", "m/s")),  # a number with its own unit keeps it
    ],
)
def test_no_list_unit_across_kinds_words_or_pairs(text, first):
    first_span = NumberScanner().scan(text)[0]
    assert (first_span.kind, first_span.unit) == first


@pytest.mark.parametrize(
    "text",
    [
        "On 2023-05-12.",
        "At 12:30.",
        "Logged at 10:30:00.123 today",
        "At 10:30:00.123.",
        "On 12/05/2023.",
        "at 2023-05-12T10:30:00Z now",
        "at 2023-05-12T10:30:00.5+02:00.",
    ],
)
def test_a_date_before_a_full_stop_stays_text(text):
    """A date or clock time followed by a full stop was not protected: "On 2023-05-12." gave the quantities
    2023, 5 and 12 and decoded as "On 2023-5-12.", "At 12:30." gave 12 and 30, "10:30:00.123" became
    "10:30:0.12"; an ISO `T...Z` timestamp was split into numbers too."""
    sc = NumberScanner()
    assert not [sp for sp in sc.scan(text) if sp.is_quantity]
    assert sc.replace(text, to_placeholder=False)[0] == text


def test_plus_minus_is_no_sign():
    """docs/processor.md §1: `+/-` joins a range, as `±` does; its "-" glued to the next number had been read as that
    number's sign: "Speed 30+/-5 km/h" was a unit-less 30 and -5 km/h, "tolerance +/-0.2 m" -0.2 m."""
    sc = NumberScanner()
    assert [(sp.value, sp.unit) for sp in sc.scan("tolerance +/-0.2 m")] == [(0.2, "m")]
    assert [(sp.value, sp.unit) for sp in sc.scan("tolerance ±0.2 m")] == [(0.2, "m")]
    text = "Speed 30+/-5 km/h, offset -0.5 m"
    placeholder, values, _ = sc.replace(text)
    assert (placeholder, values) == (
        "Speed <number_token>+/-<number_token> km/h, offset <number_token> m",
        [30, 5, -0.5],
    )
    assert sc.fill(placeholder, values) == text
    # "+-" too, as ASCII text writes "±" (version 7: "30+-5 km/h" had been a unit-less 30 and -5 km/h)
    assert [(sp.value, sp.unit) for sp in sc.scan("tolerance +-0.2 m")] == [(0.2, "m")]
    text = "Speed 30+-5 km/h, offset -0.5 m, heading +-3 deg"
    placeholder, values, spans = sc.replace(text)
    assert (placeholder, values) == (
        "Speed <number_token>+-<number_token> km/h, offset <number_token> m, heading +-<number_token> deg",
        [30, 5, -0.5, 3],
    )
    assert [sp.kind for sp in spans] == [sp.kind for sp in sc.placeholder_spans(placeholder)]
    assert sc.fill(placeholder, values) == text


@pytest.mark.parametrize(
    "text",
    [
        "Arrive at 12:30pm, then stop.",
        "Depart 08:15AM",
        "ETA 10:30Z",
        "At 14:05h the light turns red",
        "At 14:05:30UTC",
        "On 2023/05/12 the road was closed",
        "On 2023/5/12.",
    ],
)
def test_a_clock_time_before_letters_and_a_year_first_slash_date_stay_text(text):
    """docs/processor.md §1 (`date`): the hour of a clock time glued to letters ("12:30pm", "10:30Z", "14:05h") had
    been a quantity and its minutes an identifier (or, "05h", a time of 5 hours); "2023/05/12" had been three
    quantities."""
    sc = NumberScanner()
    assert [sp.reason for sp in sc.scan(text)] == ["date"]
    assert sc.replace(text) == (text, [], [])


@pytest.mark.parametrize("text", ["ratio 12:305", "at 12:30_x", "at 12:30.5 s"])
def test_a_clock_time_does_not_run_on_into_digits(text):
    assert "date" not in [sp.reason for sp in NumberScanner().scan(text)]


def test_a_decimal_after_a_clock_time_is_still_read():
    # (not a date: a decimal part follows "12:30"; as before)
    assert [sp.reason for sp in NumberScanner().scan("ratio 12:30.5")] == ["quantity", "quantity"]


@pytest.mark.parametrize(
    "text, values",
    [
        ("Speed in current lane: 12.3", [12.3]),
        ("Time step: 0.5", [0.5]),
        ("Turn: -12.5", [-12.5]),
        ("Turn: 3.0", [3.0]),
        ("Curvature at waypoint: 0.02", [0.02]),
        ("Future waypoint: 12.4, 3.1", [12.4, 3.1]),
    ],
)
def test_a_label_ending_in_an_identifier_prefix_names_a_quantity(text, values):
    """An identifier-prefix word before a colon had made every number after it an identifier (the documented
    examples, `lane 2` and `Town 05`, are integers without a colon)."""
    assert [sp.value for sp in NumberScanner().scan(text) if sp.is_quantity] == values


@pytest.mark.parametrize(
    "text",
    ["Lane: 2", "Frame: 120", "lane 2", "Town 05", "section 4.1", "lane #3", "Turn: 3", "Time step: 5"],
)
def test_identifiers_after_a_prefix_word_stay_text(text):
    assert [sp.reason for sp in NumberScanner().scan(text)] == ["identifier"]


@pytest.mark.parametrize(
    "kwargs, match",
    [
        # Before, each was accepted and ignored (or, for the last ones, failed later with another error).
        (
            dict(normalization_transforms={"Angle": "asinh"}),
            r"normalization_transforms key 'Angle' is no statistics",
        ),
        (dict(normalization_transforms={"angel": "asinh"}), r"key 'angel' is no statistics group"),
        (dict(normalization_transforms={"angle ": "asinh"}), r"key 'angle ' is no statistics group"),
        (
            dict(normalization_transforms={"angle.steering": "asinh"}),
            r"key 'angle.steering' is no statistics",
        ),
        (dict(normalization_transforms={"angle.y": "asinh"}), r"key 'angle.y' is no statistics group"),
        (
            dict(normalization_transforms={"angle@Steering": "asinh"}),
            r"key 'angle@Steering' is no statistics",
        ),
        (dict(normalization_transforms=["angle"]), r"normalization_transforms must be a dict"),
        (dict(precision={"distanse": 4}), r"precision has unknown kind 'distanse'"),
        (dict(kind_keywords={"temperature": ["temp"]}), r"kind_keywords has unknown kind 'temperature'"),
        (
            dict(normalization_stats={"speed": {"mean": 1.0}}),
            r"normalization_stats\['speed'\] lacks \['std'\]",
        ),
        (dict(normalization_stats={"speed": 1.0}), r"normalization_stats\['speed'\] must be a dict"),
    ],
)
def test_config_refuses_keys_no_number_can_have(kwargs, match):
    kwargs.setdefault("normalization", "zscore")
    with pytest.raises(ValueError, match=match):
        NumberTextConfig(**kwargs)


def test_config_takes_every_statistics_group_grammar():
    NumberTextConfig(
        normalization="zscore",
        normalization_transforms={
            "angle": "asinh",
            "coordinate.y": "asinh",
            "coordinate.y@waypoints": "asinh",
            "angle@steering": "asinh",
            "speed@speed history": "asinh",
        },
    )
    NumberTextConfig(normalization="minmax", normalization_stats={"speed": {"min": 0.0, "max": 1.0}})


def test_unicode_minus_is_a_sign():
    """U+2212 (typeset minus) had been no sign: "−2.5 deg" read as 2.5, and "at (−1.2, 3.4)" as a scalar 1.2 and
    no pair."""
    sc = NumberScanner()
    spans = [
        sp for sp in sc.scan("Steering \u22122.5 deg, at (\u22121.2, 3.4), speed \u22120.5") if sp.is_quantity
    ]
    assert [(sp.value, sp.kind, sp.pair_index) for sp in spans] == [
        (-2.5, "angle", -1),
        (-1.2, "coordinate", 0),
        (3.4, "coordinate", 0),
        (-0.5, "speed", -1),
    ]
    assert parse_number("\u22123") == -3.0
    placeholder, values, _ = sc.replace("at (\u22121.2, 3.4)")
    assert values == [-1.2, 3.4] and sc.fill(placeholder, values) == "at (-1.2, 3.4)"
    # A range with a typeset minus as its dash, as with a hyphen.
    assert [(sp.value, sp.unit) for sp in sc.scan("gap 10m\u221215m")] == [(10.0, "m"), (15.0, "m")]


@pytest.mark.parametrize(
    "text",
    [
        "angular velocity: 0.2",
        "heading angular velocity (w): -0.01",
        "yaw rate: 0.2",
        "Angular speed 0.3",
        "turn rate 1.5",
    ],
)
def test_angular_speed_keywords(text):
    """ "angular velocity" had read as a speed (its "velocity") and "yaw rate" as an angle (its "yaw")."""
    sc = NumberScanner()
    (sp,) = [s for s in sc.scan(text) if s.is_quantity]
    assert sp.kind == "angular_speed"
    placeholder, _, _ = sc.replace(text)
    assert [s.kind for s in sc.placeholder_spans(placeholder)] == ["angular_speed"]


def test_velocity_and_yaw_keep_their_kinds():
    kinds = [sp.kind for sp in NumberScanner().scan("velocity 3.2, yaw 0.1, yaw angle 0.2")]
    assert kinds == ["speed", "angle", "angle"]


@pytest.mark.parametrize(
    "kwargs, match",
    [
        # Before: a factor 0 gave 0.0 in encode_numbers and ZeroDivisionError in the processor, a negative one
        # flipped signs, True was a factor of 1, NaN / inf poisoned values later, and min_group_count=-5 was taken.
        (dict(extra_units={"kn": ["speed", 0]}), r"extra_units\['kn'\] has factor 0; .* finite number > 0"),
        (dict(extra_units={"kn": ["speed", -0.5]}), r"extra_units\['kn'\] has factor -0.5"),
        (dict(extra_units={"kn": ["speed", True]}), r"extra_units\['kn'\] must be \[kind, factor\]"),
        (dict(extra_units={"kn": ["speed", float("nan")]}), r"extra_units\['kn'\] has factor nan"),
        (dict(extra_units={"kn": ["speed", float("inf")]}), r"extra_units\['kn'\] has factor inf"),
        (dict(extra_units={"kn": "speed"}), r"extra_units\['kn'\] must be \[kind, factor\]"),
        (dict(extra_units={"": ["speed", 1.0]}), r"extra_units has the unit ''"),
        (dict(extra_units=["kn"]), r"extra_units must be a dict"),
        (dict(min_group_count=-5), r"min_group_count must be a whole number >= 0, got -5"),
    ],
)
def test_config_refuses_meaningless_units_and_counts(kwargs, match):
    with pytest.raises(ValueError, match=match):
        NumberTextConfig(**kwargs)


def test_a_number_with_a_huge_exponent_is_read():
    # It raised Python's "Exceeds the limit (4300 digits) for integer string conversion" from written_decimals.
    big, tiny = "1e" + "9" * 10000, "1e-" + "9" * 10000
    assert written_decimals(big) == 0 and written_decimals(tiny) == 10**12
    assert written_decimals("1e-" + "0" * 5000 + "3") == 3
    spans = NumberScanner().scan(f"x {big} and {tiny}")
    assert [sp.reason for sp in spans] == ["inexact", "quantity"]


@pytest.mark.parametrize(
    "text, quantities",
    [
        ("Gap 1,050 m.", []),
        ("a 1,000.5 m gap", []),
        ("-12,500 m and 3 m", ["3"]),
        ("[100,200]", ["100", "200"]),
        ("(1,200)", ["1", "200"]),
        ("at (1,200) and 3,000 m", ["1", "200"]),
        ("Speed history: 25.00, 25.00", ["25.00", "25.00"]),
        ("waypoints:(4.71,0.00),(18.90,100)", ["4.71", "0.00", "18.90", "100"]),
        # (docs/processor.md: digit groups of three after commas without blanks are one number, even before a unit)
        ("10,200,300 m/s", []),
        ("10, 200, 300 m/s", ["10", "200", "300"]),
        ("[10,200,300] m/s", ["10", "200", "300"]),
        # also glued to its unit (it had been the distances 1 m and 200 m, the speeds 1 and 200 km/h)
        ("Gap 1,200m ahead", []),
        ("Speed 1,200km/h", []),
        ("Distance 12,500.5m", []),
        ("Gap 1,2000m", ["1", "2000"]),  # (no thousands: four digits)
        # before a comma that ends a clause (they had been the numbers 1 and 50, "Gap 1,50, then" in the text arm)
        ("Gap 1,050, then 3 m", ["3"]),
        ("Gaps 1,050, 2,000.5, and 3 m", ["3"]),
    ],
)
def test_thousands_separators_stay_text(text, quantities):
    """ "Gap 1,050 m." had read as the numbers 1 and 50 and decoded as "1,50" (another number), "1,000.5" as
    "1,0.5". Such a number now stays text outside brackets; pairs and lists in brackets are read as before."""
    sc = NumberScanner()
    assert [sp.text for sp in sc.scan(text) if sp.is_quantity] == quantities
    assert sc.replace(text, to_placeholder=False)[0] == text.replace("0.00", "0").replace(
        "18.90", "18.9"
    ).replace("25.00", "25")
    assert [sp.text for sp in NumberScanner(NumberTextConfig(keep_thousands=False)).scan("Gap 1,050 m.")] == [
        "1",
        "050",
    ]


def test_fit_does_not_warn_about_transform_keys_the_data_lacks():
    # The main job's default keys on data without headings: no misspelling to report.
    sc = NumberScanner(
        NumberTextConfig(
            normalization="zscore",
            normalization_transforms={"angle@heading": "asinh", "angle@steering": "asinh"},
        )
    )
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        stats = sc.fit_normalization([f"Steering: {i / 10} degrees." for i in range(30)])
    assert "angle@steering" in stats


@pytest.mark.parametrize("blank", ["\u00a0", "\u202f", "\u2009", "\u2007"])
def test_a_no_break_or_thin_space_is_a_blank(blank):
    """Typeset text writes a no-break or thin space between a number and its unit (the SI's narrow no-break space),
    a count and its noun, a prefix and its index. They had been no blank: "30\u00a0km/h" was a unit-less 30 (fed
    as 30 m/s with convert_units), "5\u00a0vehicles" and "lane\u00a02" quantities; now read as with a space. The
    text keeps its blanks."""
    sc = NumberScanner(NumberTextConfig(convert_units=True))
    text = f"Speed 30{blank}km/h, gap 12.5{blank}m, 5{blank}vehicles in lane{blank}2, speed 5{blank}meters per second."
    with_space = text.replace(blank, " ")
    read = [(sp.value, sp.reason, sp.kind, sp.unit) for sp in sc.scan(text)]
    assert read == [(sp.value, sp.reason, sp.kind, sp.unit) for sp in sc.scan(with_space)]
    assert read[:4] == [
        (30.0, "quantity", "speed", "km/h"),
        (12.5, "quantity", "distance", "m"),
        (5.0, "count", "", ""),
        (2.0, "identifier", "", ""),
    ]
    placeholder, values, _ = sc.replace(text)
    assert blank in placeholder and placeholder.replace(blank, " ") == sc.replace(with_space)[0]
    assert values == pytest.approx([30 / 3.6, 12.5, 5.0])
    assert sc.fill(placeholder, values) == text


@pytest.mark.parametrize(
    ("text", "unit", "kind", "canonical"),
    [
        ("Speed 5 m / s.", "m / s", "speed", 5.0),
        ("Speed 5 m/ s.", "m/ s", "speed", 5.0),
        ("Speed 5 m /s.", "m /s", "speed", 5.0),
        ("Speed 36 km / h ahead", "km / h", "speed", 10.0),
        ("Speed 36 KM / H", "KM / H", "speed", 10.0),
        ("Accel 2 m / s^2", "m / s^2", "acceleration", 2.0),
        ("yaw rate 3 deg / s", "deg / s", "angular_speed", 3.0),
    ],
)
def test_a_compound_unit_with_a_spaced_slash_is_that_unit(text, unit, kind, canonical):
    """A blank on either side of a compound unit's slash (scanner version 6): "Speed 5 m / s" had been 5 m, a
    distance (fed as one, de-normalised as one), "36 km / h" 36 km (36,000 m with `convert_units`)."""
    sc = NumberScanner(NumberTextConfig(convert_units=True))
    (sp,) = sc.scan(text)
    assert (sp.unit, sp.kind) == (unit, kind)
    assert sc.replace(text)[1] == [pytest.approx(canonical)]
    _round_trips(NumberScanner(), text)


@pytest.mark.parametrize(
    ("text", "reads"),
    [
        ("gap 20 m / speed 5 m/s", [("m", "distance"), ("m/s", "speed")]),
        ("gap 20 m / 5 s", [("m", "distance"), ("s", "time")]),
        ("gap 5 m /  s", [("m", "distance")]),
    ],
)
def test_a_slash_before_no_unit_leaves_the_unit_before_it(text, reads):
    """Only a unit of the table is read across a spaced slash: a slash before a word, a number or two blanks is text."""
    assert [(sp.unit, sp.kind) for sp in NumberScanner().scan(text)] == reads


@pytest.mark.parametrize(
    ("text", "blank"),
    [("Drive on the 4-lane road.", "Drive on the 4 lane road."), ("a 3-car queue", "a 3 car queue")],
)
def test_a_count_joined_to_its_noun_by_a_hyphen_is_a_count(text, blank):
    """A compound adjective's hyphen (scanner version 6): "a 4-lane road" had been the scalar quantity 4, while "a 4
    lane road" and "4 lanes" stay text (an object count, the paper's rule)."""
    for t in (text, blank):
        (sp,) = NumberScanner().scan(t)
        assert (sp.reason, sp.is_quantity) == ("count", False), t
    # A hyphen before a number or no noun is as before: a range, a quantity.
    assert [sp.reason for sp in NumberScanner().scan("2-3 cars, a 50-meter gap")] == [
        "quantity",
        "count",
        "quantity",
    ]


@pytest.mark.parametrize(
    ("text", "reads"),
    [
        ("It is 1,5 m away", [("1", "quantity", "m"), ("5", "quantity", "m")]),
        ("It is 1 200 m away", [("1", "quantity", ""), ("200", "quantity", "m")]),
        ("It is 1\u2009200 m away", [("1", "quantity", ""), ("200", "quantity", "m")]),
        ("It is 3/4 mile away", [("3", "quantity", ""), ("4", "quantity", "mile")]),
        ("a 50-meter gap", [("50", "quantity", "")]),
        ("a 30-km/h zone", [("30", "quantity", "")]),
        ("Heading 15º", [("15", "identifier", "")]),
        ("Heading 15 º", [("15", "quantity", "")]),
    ],
)
def test_the_documented_limits_of_notation(text, reads):
    """docs/processor.md, Known limits: a decimal comma, a blank thousands separator, a fraction and a unit after a
    hyphen are read as the numbers their digits spell; `º` (the ordinal indicator) is no degree sign."""
    assert [(sp.text, sp.reason, sp.unit) for sp in NumberScanner().scan(text)] == reads
    _round_trips(NumberScanner(), text)
