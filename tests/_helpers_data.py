"""A small dataset folder in the `drivecode data` format (speed-only answers), for CLI tests that train."""

from __future__ import annotations

from pathlib import Path

from drivecode_hf.data.dataset_io import finish_dataset_write, start_dataset_write


def speed_sample(i: int, split: str) -> dict:
    """Sample `i`: a two-speed history and a speed + steering answer that grows with `i`."""
    speed = 20.0 + i / 4
    return {
        "id": f"highway-s0-e{i:05d}-t0000", "scenario": "highway", "episode": i, "step": 0, "split": split,
        "conversations": [
            {"from": "human", "value": f"Speed history: {speed:.2f}, {speed + 0.1:.2f} m/s. Predict the speed."},
            {"from": "gpt", "value": f"Speed: {speed + 0.2:.2f} m/s. Steering: 0.00 degrees."},
        ],
        "targets": {"speed": speed + 0.2, "steer": 0.0, "accel": 0.4, "waypoints": [[1.0, 0.0]] * 6,
                    "action": "The car speeds up.", "justification": "The road ahead is clear."},
    }  # fmt: skip


def write_speed_dataset(out: Path, n_train: int, n_test: int) -> Path:
    """Writes `n_train` + `n_test` samples (test ids follow the train ones) as a dataset folder at `out`."""
    samples = [speed_sample(i, "train") for i in range(n_train)]
    samples += [speed_sample(i, "test") for i in range(n_train, n_train + n_test)]
    meta = {
        "generator": "drivecode_hf.data.highway.generate_dataset",
        "settings": {},
        "counts": {"train": n_train, "test": n_test},
    }
    finish_dataset_write(start_dataset_write(out), out, samples, meta)
    return out


# One DriveGPT4 BDD-X label-file entry (docs/data.md's layout): action, why, then speed and turning angle.
BDDX_ROW = {
    "id": "1_3",
    "image": "0a1b2c3d.png",
    "idx_list": [0, 4, 8],
    "time_length": 8.0,
    "conversations": [
        {"from": "human", "value": "<video>\nWhat is the action of ego car?"},
        {"from": "gpt", "value": "The car slows down"},
        {"from": "human", "value": "Why does the ego car doing this?"},
        {"from": "gpt", "value": "Because the traffic light turns red"},
        {"from": "human", "value": "Predict the speed and turning angle of the ego car"},
        {"from": "gpt", "value": "Speed: 5.31, Turning angle: -2.5"},
    ],
}


# The targets of one generated sample, as `format_answer` writes them (tests/test_answers.py's round trip).
ANSWER_TARGETS = {
    "speed": 23.41,
    "steer": -0.52,
    "accel": 0.31,
    "waypoints": [[4.71, 0.0], [9.43, 0.02], [14.16, -0.05], [18.9, 0.09], [23.65, 0.13], [28.41, 0.18]],
    "action": "The car keeps its lane.",
    "justification": "The road ahead is clear.",
}
