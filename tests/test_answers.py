"""The fixed answer format: format -> parse round trip, tolerance to spacing, malformed answers."""

import math

import pytest
from _helpers_data import ANSWER_TARGETS

from drivecode_hf.evaluation.answers import (
    ParsedAnswer,
    format_answer,
    format_number,
    loose_field,
    parse_answer,
)

TARGETS = ANSWER_TARGETS


def test_format_is_the_documented_line():
    text = format_answer(TARGETS)
    assert text == (
        "Speed: 23.41 m/s. Steering: -0.52 degrees. Acceleration: 0.31 m/s^2. Waypoints: (4.71, 0.00), "
        "(9.43, 0.02), (14.16, -0.05), (18.90, 0.09), (23.65, 0.13), (28.41, 0.18). "
        "Action: The car keeps its lane. Justification: The road ahead is clear."
    )


def test_round_trip():
    parsed = parse_answer(format_answer(TARGETS))
    assert parsed.ok and parsed.error is None
    assert parsed.to_targets() == {**TARGETS, "waypoints": [list(p) for p in TARGETS["waypoints"]]}


def test_negative_zero_is_written_as_zero():
    assert format_number(-0.001) == "0.00"
    assert format_number(-0.005) in ("-0.01", "0.00")  # banker's rounding of binary floats, never "-0.00"
    assert "-0.00" not in format_answer({**TARGETS, "steer": -0.0001})


def test_tolerant_to_spacing_case_and_units():
    text = (
        "speed :23.41  Steering angle: -0.52 deg.  ACCELERATION:0.31. waypoints:(4.71,0.00),( 9.43 , 0.02 ),"
        "(14.16,-0.05),(18.90,0.09),(23.65,0.13),(28.41,0.18) action: keeps lane. justification:clear road."
    )
    parsed = parse_answer(text)
    assert parsed.ok, parsed.error
    assert (parsed.speed, parsed.steer, parsed.accel) == (23.41, -0.52, 0.31)
    assert parsed.waypoints[1] == (9.43, 0.02)
    assert parsed.action == "keeps lane."
    assert parsed.justification == "clear road."


def test_number_spellings():
    parsed = parse_answer(format_answer(TARGETS).replace("23.41", "2.341e1").replace("-0.52", "-.52"))
    assert parsed.ok and math.isclose(parsed.speed, 23.41) and parsed.steer == -0.52


@pytest.mark.parametrize(
    "mutate, message",
    [
        (lambda t: t.replace("Speed: 23.41", "Speed: fast"), "speed: no number ('fast m/s.')"),
        (lambda t: t.replace("Steering: -0.52 degrees. ", ""), "steer: missing"),
        (lambda t: t.replace(", (28.41, 0.18)", ""), "waypoints: expected 6 (x, y) pairs, found 5"),
        (lambda t: t.split(" Justification:")[0], "justification: missing"),
        (lambda t: t.replace("Action: The car keeps its lane.", ""), "action: missing"),
        (lambda t: "", "speed: missing"),
    ],
)
def test_malformed_answers_fail_and_name_the_field(mutate, message):
    parsed = parse_answer(mutate(format_answer(TARGETS)))
    assert isinstance(parsed, ParsedAnswer)
    assert not parsed.ok
    assert message in parsed.error


def test_non_string_answer_does_not_raise():
    parsed = parse_answer(None)  # type: ignore[arg-type]
    assert not parsed.ok and "not a string" in parsed.error


def test_format_rejects_bad_targets():
    with pytest.raises(KeyError, match="speed"):
        format_answer({k: v for k, v in TARGETS.items() if k != "speed"})
    with pytest.raises(ValueError, match="non-finite"):
        format_answer({**TARGETS, "speed": float("nan")})
    with pytest.raises(ValueError, match="pairs"):
        format_answer({**TARGETS, "waypoints": [[1.0, 2.0, 3.0]]})


@pytest.mark.parametrize(
    "mutate, field",
    [
        (lambda t: t.split(" degrees.")[0][: -len("2")], "steer"),  # cut mid-number: "Steering: -0.5"
        (lambda t: "Speed: 2", "speed"),  # a number the end of the text cut off
        (lambda t: t.replace("23.41", "23.41.3"), "speed"),  # garbled, not its valid prefix
        (lambda t: t.replace("23.41", "1,234"), "speed"),
        (
            lambda t: t.replace("(9.43, 0.02)", "(9.43 0.02)"),
            "waypoints",
        ),  # a pair that is not one would shift
        (lambda t: t.replace("(9.43, 0.02)", "(nan, 0.02)"), "waypoints"),  # the later points up by one
        (lambda t: t.replace("(9.43, 0.02)", "(9.43, 0.02, 1)"), "waypoints"),
        (lambda t: t.replace("23.41", "2x5"), "speed"),  # a unit glued between two numbers, not 2
        (lambda t: t.replace("23.41 m/s", "23.41 m/s5"), "speed"),
        # These had read a wrong number, not failed: 1, 1, 5 m/s (the km/h lost), 2.3, 5.
        (lambda t: t.replace("23.41", "1_000"), "speed"),
        (lambda t: t.replace("23.41", "1'000"), "speed"),
        (lambda t: t.replace("23.41 m/s", "5-6 km/h"), "speed"),
        (lambda t: t.replace("23.41", "2.3×10^1"), "speed"),
        (lambda t: t.replace("23.41", "5 x 10"), "speed"),
    ],
)
def test_a_number_or_pair_that_cannot_be_read_fails_its_field_instead_of_reading_wrong(mutate, field):
    parsed = parse_answer(mutate(format_answer(TARGETS)))
    assert field in parsed.failed_fields and getattr(parsed, field) is None, parsed


@pytest.mark.parametrize("blank", ["\r\n", "\u00a0", "\u2009", "\u3000", "\x0b", "\x0c"])
def test_any_blank_between_waypoint_pairs_is_read(blank):
    # Only " ", "\t" and "\n" passed between the pairs ("unreadable text between the pairs ('\\r')"), though the
    # pairs themselves read any blank; other text there still fails the field.
    text = format_answer(TARGETS)
    assert "), (" in text
    parsed = parse_answer(text.replace("), (", f"),{blank}("))
    assert parsed.waypoints == parse_answer(text).waypoints and "waypoints" not in parsed.failed_fields, (
        parsed
    )
    assert "waypoints" in parse_answer(text.replace("), (", "), x (", 1)).failed_fields


def test_units_convert_and_labels_are_words():
    parsed = parse_answer(
        format_answer(TARGETS).replace("23.41 m/s", "72 km/h").replace("-0.52 degrees", "0.02 rad")
    )
    assert (
        parsed.ok
        and parsed.speed == pytest.approx(20.0)
        and parsed.steer == pytest.approx(math.degrees(0.02))
    )
    assert parse_answer("Speed: 45 mph.").speed == pytest.approx(20.1168)
    # The processor's spellings too: these were read in the answer's unit (36 km/hr as 36 m/s), scored as a wrong
    # answer with no parse failure.
    for written, want in [
        ("Speed: 36 km/hr.", 10.0),
        ("Speed: 36 KMPH.", 10.0),
        ("Speed: 22.37 miles per hour.", 22.37 * 0.44704),
        ("Speed: 10 ft/s.", 3.048),
        ("Steering: 0.1 radian.", math.degrees(0.1)),
    ]:
        parsed = parse_answer(written)
        assert (parsed.speed if written.startswith("Speed") else parsed.steer) == pytest.approx(want), written
    for squared in ("m/s^2", "m/s ^ 2", "m/s²", "m/s2"):  # every spelling of the square reads as the unit
        assert parse_answer(f"Acceleration: -0.3 {squared}.").accel == -0.3, squared
    assert (
        parse_answer("Speed: 5 degrees.").speed == 5.0
    )  # a wrong unit keeps the label (docs/processor.md §5)
    # "Airspeed:" is not "Speed:", and "reaction:" inside a sentence is not the Action field.
    text = "Airspeed: 3 m/s. " + format_answer(TARGETS).replace("clear.", "clear, no reaction: needed.")
    parsed = parse_answer(text)
    assert parsed.speed == 23.41 and parsed.action == "The car keeps its lane."
    assert parse_answer(
        format_answer(TARGETS).replace("Action:", "Action:" + " " * 20000)
    ).ok  # linear, not quadratic


def test_km_per_hours_reads_as_the_processor_reads_it():
    """ "36 km/hours" and "36 km/hrs" had been read in the answer's unit (36 m/s, a wrong answer and no parse failure):
    the processor's table now has them, and `parse_answer` reads that table; the worded speeds too."""
    for written, want in [
        ("Speed: 36 km/hours.", 10.0),
        ("Speed: 36 km/hrs.", 10.0),
        ("Speed: 36 KM / Hrs.", 10.0),
        ("Speed: 36 kilometers per hour.", 10.0),
        ("Speed: 36 kilometres per hour.", 10.0),
        ("Speed: 3 meters per second.", 3.0),
        ("Speed: 3 metres per second.", 3.0),
    ]:
        assert parse_answer(written).speed == pytest.approx(want), written
    text = format_answer(TARGETS).replace("23.41 m/s", "90 km/hours")
    parsed = parse_answer(text)
    assert parsed.ok and parsed.speed == pytest.approx(25.0)


def test_free_text_reads_the_field_word_as_a_whole_word():
    """`loose_field` (the loaders' free-text reading, `number_after`) read "speed" inside "speeding" and "angle"
    inside "triangle": "The car is speeding up because the light turned green 2 seconds ago" gave speed 2."""
    for text in [
        "The car is speeding up because the light turned green 2 seconds ago",
        "It speeds up to 9",
        "The speedometer shows 12",
        "The airspeed is 3",
    ]:
        assert loose_field(text, "speed") is None, text
    for text in ["It passes a triangle 3", "The rectangle 3", "An angled 3", "Of course it turns 3 times"]:
        assert loose_field(text, "steer") is None, text
    assert loose_field("It is speeding up: its speed is 4.2 and its course is 1.5", "speed") == 4.2
    assert loose_field("It is speeding up: its speed is 4.2 and its course is 1.5", "steer") == 1.5
    assert loose_field("Speed: 5.31, Turning angle: -2.5", "steer") == -2.5


def test_free_text_reads_units_and_refuses_what_parse_answer_refuses():
    """`loose_field` / `number_after` read the number as written: "the speed is 20 km/h" gave 20 (targets are m/s),
    "a turning angle of 0.1 rad" 0.1 (targets are degrees), and the start of a number running on into another
    ("5-6 km/h" gave 5, "1_000" 1). They read units as `parse_answer` does, and a number they cannot read is None."""
    for text, want in [
        ("The speed is 20 km/h.", 20 / 3.6),
        ("It drives at a speed of 30 mph", 30 * 0.44704),
        ("Its speed is 36 kilometers per hour and rising", 10.0),
        ("The speed is 5.31 and the turning angle is -2.5", 5.31),  # a word that is no unit: the field's
        ("Speed: 5.31, Turning angle: -2.5", 5.31),
    ]:
        assert loose_field(text, "speed") == pytest.approx(want), text
    for labelled in ("Speed: 20 km/h.", "Speed: 30 MPH.", "Steering: 0.1 rad."):  # as parse_answer reads them
        parsed = parse_answer(labelled)
        assert (
            loose_field(labelled, "speed") == parsed.speed and loose_field(labelled, "steer") == parsed.steer
        )
    for text, want in [
        ("A turning angle of 0.1 rad", math.degrees(0.1)),
        ("The steering angle is 3 degrees", 3.0),
        ("It turns at a course of -2.5°", -2.5),
    ]:
        assert loose_field(text, "steer") == pytest.approx(want), text
    for text in [
        "The speed is 5-6 km/h",
        "The speed is 1_000",
        "The speed is 1,234 m/s",
        "The speed is 23.41.3",
        "The speed is 2.3×10^1",
        "The speed is 2x5",
        "The speed is 1e999",
        "The speed drops, the car ahead is 5 m away",  # another quantity near the word: not a speed of 5 m/s
        "Its speed is 5 degrees",
        "The speed is 9 m/s^2",
    ]:
        assert loose_field(text, "speed") is None, text
    assert loose_field("The turning angle is 3 deg/s", "steer") is None
    assert loose_field("The speed is 5.31", "speed", complete=False) is None  # may have been cut off
    assert loose_field("The speed is 20 km", "speed", complete=False) is None  # "20 km/h" cut off
    assert loose_field("The speed is 20 km/h.", "speed", complete=False) == pytest.approx(20 / 3.6)


def test_free_text_reads_no_number_of_another_clause_or_a_limit():
    """The first number within 40 characters after "speed" was read whatever lay between: "The speed limit of 25
    mph, going 10 m/s" gave 11.18 m/s (the limit), "The speed is five, 3 cars ahead" 3. None is a failed field."""
    for text in [
        "The speed limit of 25 mph, going 10 m/s",
        "The speed is within the speed limit of 25",
        "It keeps its speed below the limit of 25 mph",
        "Its speed, under the speed limit of 25, is 4.2",
        "The speed is five, 3 cars ahead",
        "The speed is low; 3 cars ahead",
    ]:
        assert loose_field(text, "speed") is None, text
    assert loose_field("Under the speed limit of 25 mph, its speed is 10 m/s", "speed") == 10.0
    assert loose_field("The steering is straight, 2 cars ahead", "steer") is None


def test_a_unit_cut_off_by_the_end_of_the_text_fails_its_field():
    """An answer that may be cut off (no end-of-sequence) read "Speed: 72 km" (of "72 km/h") as 72 m/s and
    "Steering: 0.1 ra" (of "0.1 rad") as 0.1 degrees: the unit still to come was read as the answer's."""
    for text, name in [
        ("Speed: 72 km", "speed"),
        ("Speed: 72 ", "speed"),
        ("Speed: 5 m", "speed"),  # "5 mph" as well as "5 m/s"
        ("Speed: 20 m/s. Steering: 0.1 ra", "steer"),
        ("Speed: 20 m/s. Steering: 1.0 deg. Acceleration: 0.3 m/s", "accel"),  # "m/s^2" cut off
    ]:
        parsed = parse_answer(text)
        assert getattr(parsed, name) is None and name in parsed.failed_fields, text
        assert "cut off" in parsed.error, parsed.error
    assert parse_answer("Speed: 72 km", complete=True).speed == 72.0  # whole: a wrong unit keeps the label
    assert parse_answer("Speed: 72 km/h").speed == pytest.approx(20.0)  # a unit of the field is whole
    assert parse_answer("Speed: 72 km/h. Steering: 0.1 rad").steer == pytest.approx(math.degrees(0.1))
    assert parse_answer("Speed: 72 km Steering: 1.0.").speed == 72.0  # not at the end: not cut off
    assert loose_field("The speed is 20 km", "speed", complete=False) is None
    assert loose_field("The speed is 20 km/h", "speed", complete=False) == pytest.approx(20 / 3.6)


def test_format_answer_refuses_what_parse_answer_could_not_read_back():
    with pytest.raises(ValueError, match="5 waypoints; an answer carries 6"):
        format_answer({**TARGETS, "waypoints": TARGETS["waypoints"][:5]})
    for bad in ("", "Brake; justification: see below"):
        with pytest.raises(ValueError, match=r"targets\['action'\] = .* is empty or holds a field label"):
            format_answer({**TARGETS, "action": bad})
    with pytest.raises(ValueError, match="decimals must be an int >= 0"):
        format_answer(TARGETS, decimals=-1)
    with pytest.raises(TypeError, match="parse_answers takes a list of texts"):
        from drivecode_hf.evaluation.answers import parse_answers

        parse_answers("Speed: 3 m/s.")


def test_a_number_that_ends_a_text_that_may_be_cut_off_is_named_so():
    """`failure_reasons` said "no number ('72')" for "Speed: 72" (a number that ends an answer without
    end-of-sequence: "72.5" may have been cut off), where "Speed: 72 " said "cut off after its number"."""
    for text, name, shown in [
        ("Speed: 72", "speed", "'72'"),
        ("Speed: 5.31, Turning angle: -2.5", "steer", "'-2.5'"),
    ]:
        parsed = parse_answer(text)
        assert getattr(parsed, name) is None and name in parsed.failed_fields
        assert f"{name}: cut off after its number ({shown})" in parsed.error, parsed.error
    assert "speed: no number ('fast')" in parse_answer("Speed: fast").error  # no number at all: as before
    assert parse_answer("Speed: 72", complete=True).speed == 72.0


@pytest.mark.parametrize("unit", ["ms-1", "ms^-1", "ms⁻¹", "m·s⁻¹", "m s⁻¹", "m s^-1"])
def test_the_processors_spellings_of_metres_per_second_are_read(unit):
    """The unit pattern read "ms" of "ms-1" / "ms^-1" and then a number: parse_answer called "Speed: 8 ms-1"
    unreadable; it read "ms⁻¹" as "ms" and "m·s⁻¹" as "m", no speed units (8 m/s by luck in a labelled field, but
    milliseconds and metres in free text, None there), though the processor's unit table has all of them."""
    parsed = parse_answer(f"Speed: 8 {unit}. Steering: 1.5 degrees. Acceleration: 0.3 m/s^2.")
    assert "speed" not in parsed.failed_fields and parsed.speed == 8.0
    assert loose_field(f"The speed is 8 {unit}.", "speed") == 8.0
    accel = unit.replace("1", "2").replace("¹", "²")  # the acceleration's spelling, "ms-2", "m·s⁻²"
    parsed = parse_answer(f"Speed: 8 m/s. Acceleration: -0.5 {accel}. Waypoints: (1.0, 2.0).")
    assert "accel" not in parsed.failed_fields and parsed.accel == -0.5
    # (a number glued on after the unit still runs on: "ms-10" is no "ms-1" and a 0)
    if unit in ("ms-1", "ms^-1"):
        assert "speed" in parse_answer(f"Speed: 8 {unit}0. Steering: 1.5 degrees.").failed_fields
