"""bench/faults.py's figures from synthetic scenario results: a bench that cannot fail is caught.

Each case is a result the harness could give (late, early, missing detections; a learner below
and above the reference gaits) and the figures and target verdicts the bench must make of it.
"""

from __future__ import annotations

from typing import Any

import pytest

from bench import faults


def detection(segment: int = 2, cycles: int | None = 2, steps: int | None = 1, **extra: Any):
    return {
        "segment": segment,
        "latency_cycles": cycles,
        "latency_from_shown_cycles": None,
        "latency_steps": steps,
        "latency_s": None if cycles is None else cycles * 0.0657,
        "early": False,
    } | extra


def result(
    detections: list[dict[str, Any]] | None = None,
    expected: list[int] | None = None,
    relearnings: list[dict[str, Any]] | None = None,
    resume_s: float | None = None,
    false_positives: int = 0,
) -> dict[str, Any]:
    detections = detections or []
    return {
        "detections": detections,
        "segments_named": [d["segment"] for d in detections],
        "expected_segments": expected,
        "false_positives": false_positives,
        "resume_s": resume_s,
        "relearnings": relearnings or [],
        "passed": True,
        "refinements": [],
        "refinement": None,
        "speed_after_mm_per_s": None,
        "speed_end_mm_per_s": None,
    }


def relearning(k: int, learned: float, kept: float, **extra: Any) -> dict[str, Any]:
    """A relearning over k working segments with the learner's own and the kept gait at the
    given fractions (of the optimum for k <= 4, of the better reference for k = 5)."""
    record: dict[str, Any] = {
        "working_segments": list(range(k)),
        "kept": "learned" if learned >= kept else "reference",
        "learned_vs_optimum": learned if k <= 4 else None,
        "kept_vs_optimum": kept if k <= 4 else None,
        "learned_vs_best_reference": learned,
        "kept_vs_best_reference": kept,
        "learner_beat_reference": learned > 1.0 if k == 5 else learned >= kept,
    }
    return record | extra


def target(report: dict[str, Any], key: str) -> bool:
    return bool(report["targets"][key]["met"])


def test_a_late_dead_servo_detection_misses_its_target():
    report = faults.summarise({"dead-middle": result([detection(cycles=5)], [2])}, {})
    assert report["detect_cycles_max"] == 5
    assert not target(report, "detect_cycles_max")
    on_time = faults.summarise({"dead-middle": result([detection(cycles=3)], [2])}, {})
    assert on_time["detect_cycles_max"] == 3 and target(on_time, "detect_cycles_max")


def test_the_phase_sweep_counts_in_the_worst_case():
    report = faults.summarise(
        {"weak-head": result([detection(segment=5, steps=2)], [5])},
        {
            "weak-head+1": result([detection(segment=5, steps=3)], [5]),
            "weak-head+2": result([], [5]),
        },
    )
    assert report["detect_steps_max"] is None  # +2 missed it
    assert report["detect_steps_max_of_detected"] == 3
    assert not target(report, "detect_steps_max")
    assert report["phase_sweep"]["weak-head"] == {"steps": [2, 3, None]}


def test_a_missed_detection_fails_the_latency_target_and_is_counted():
    report = faults.summarise(
        {
            "dead-middle": result([], expected=[2]),  # nothing named: missed
            "dead-tail": result([detection(segment=0, cycles=2)], [0]),
        },
        {"stuck-head+4": result([], expected=[5])},
    )
    assert report["detect_cycles_max"] is None  # no finite worst case
    assert report["detect_cycles_max_of_detected"] == 2
    assert report["missed_detections"] == 2
    assert report["missed"] == ["dead-middle: segment 2", "stuck-head+4: segment 5"]
    assert not target(report, "detect_cycles_max") and not target(report, "missed_detections")


def test_a_run_that_expects_no_verdict_is_no_missed_detection():
    # a stuck servo in an end segment is harmless there: the scenario expects no verdict
    report = faults.summarise(
        {
            "stuck-head": result([], expected=[]),
            "stuck-middle": result([detection(cycles=2)], [2]),
        },
        {"stuck-head+1": result([], expected=[])},
    )
    assert report["detect_cycles_max"] == 2 and report["missed_detections"] == 0
    assert report["stuck_detect_cycles_max_from_onset"] == 2
    assert target(report, "detect_cycles_max")
    # but one whose scenario names no expectation is held to its faulted segments
    unnamed = result([], expected=None) | {"faulted_segments": [2]}
    held = faults.summarise({"dead-middle": unnamed}, {})
    assert held["detect_cycles_max"] is None and held["missed"] == ["dead-middle: segment 2"]


def test_an_unknown_latency_is_no_worst_case():
    report = faults.summarise(
        {
            "weak-tail": result([detection(segment=0, steps=None)], [0]),
            "weak-head": result([detection(segment=5, steps=1)], [5]),
        },
        {},
    )
    assert report["detect_steps_max"] is None and not target(report, "detect_steps_max")
    assert report["detect_steps_max_of_detected"] == 1


def test_a_stuck_servo_is_judged_from_when_it_showed():
    shown = detection(segment=5, cycles=7, latency_from_shown_cycles=2)
    report = faults.summarise({"stuck-head": result([shown], [5])}, {})
    assert report["detect_cycles_max"] == 2
    assert report["stuck_detect_cycles_max_from_onset"] == 7


def test_misattributed_and_false_positives_count_every_wrong_or_early_verdict():
    report = faults.summarise(
        {
            "dead-middle": result([detection()], [2], false_positives=1),
            "healthy-10000-cycles": result([detection(segment=4)]),
            "noisy-current-middle": result(),
        },
        {},
    )
    assert report["misattributed"] == 1 and report["false_positives"] == 1
    assert not target(report, "misattributed") and not target(report, "false_positives")


def test_a_learner_below_the_references_fails_although_the_kept_gait_passes():
    # what keep_best hid: the reference gaits are kept, the learner's own gait is slower
    report = faults.summarise(
        {
            "dead-middle": result(relearnings=[relearning(5, 0.88, 1.0)]),
            "three-fail": result(
                relearnings=[
                    relearning(5, 1.01, 1.01),
                    relearning(4, 0.97, 0.986),
                    relearning(3, 0.85, 0.976),
                ]
            ),
        },
        {},
    )
    assert report["learned_k5_vs_best_baseline"] == 0.88
    assert report["kept_k5_vs_best_baseline"] == 1.0
    assert report["learned_fraction_k3"] == 0.85 and report["kept_fraction_k3"] == 0.976
    assert report["learned_fraction_k4"] == 0.97
    assert not target(report, "learned_k5_vs_best_baseline")
    assert not target(report, "learned_fraction_k3")
    assert target(report, "learned_fraction_k4")
    assert target(report, "kept_k5_vs_best_baseline") and target(report, "kept_fraction_k3")
    assert report["learner_beat_reference"] == "1/4"
    assert report["kept_counts"] == {"learned": 1, "reference": 3}
    assert [r["scenario"] for r in report["relearnings"]] == ["dead-middle"] + ["three-fail"] * 3


def test_a_learner_above_the_references_meets_its_targets():
    report = faults.summarise(
        {
            "dead-head": result(relearnings=[relearning(5, 1.008, 1.008)]),
            "two-fail": result(relearnings=[relearning(5, 1.01, 1.01), relearning(4, 1.0, 1.0)]),
            "three-fail": result(relearnings=[relearning(3, 0.99, 0.99)]),
        },
        {},
    )
    for key in ("learned_fraction_k3", "learned_fraction_k4", "learned_k5_vs_best_baseline"):
        assert target(report, key), key
    assert report["learner_beat_reference"] == "4/4"


def test_no_relearning_measured_is_no_target_met():
    report = faults.summarise({"dead-middle": result([detection()], [2])}, {})
    assert report["learned_fraction_k3"] is None and not target(report, "learned_fraction_k3")
    assert report["learner_beat_reference"] == "0/0"


@pytest.mark.parametrize(
    ("resume_s", "met"), [(9.9, True), (10.0, True), (10.1, False), (None, False)]
)
def test_the_cold_resume_target(resume_s, met):
    report = faults.summarise({"dead-middle": result([detection()], [2], resume_s=resume_s)}, {})
    assert target(report, "resume_s_max_cold") is met


def test_the_commissioning_of_every_run_is_counted():
    def commissioned(found_all: bool, passed: bool, calibrated_for: str, wall_s: float):
        record = {
            "scan_found_all": found_all,
            "selftest_passed": passed,
            "wall_s": wall_s,
            "profile": {"calibrated_for": calibrated_for, "cached": True},
        }
        return result() | {"commissioning": record}

    report = faults.summarise(
        {
            "dead-middle": commissioned(True, True, "broken-link-head", 1.4),
            "refine-wider-pipe": commissioned(True, False, "refine-wider-pipe", 1.6),
            "uncommissioned": result() | {"commissioning": None},
        },
        {"dead-middle+1": commissioned(False, True, "broken-link-head", 2.1)},
    )
    assert report["commissioning"] == {
        "runs": 3,
        "scan_found_all": 2,
        "selftest_passed": 2,
        "calibrated_for": ["broken-link-head", "refine-wider-pipe"],
        "wall_s_max": 2.1,
    }
