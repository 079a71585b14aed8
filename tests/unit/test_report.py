"""The build report's counts reconcile: every line, every accepted drawing and each of its
augmented copies, every planned trajectory."""

from __future__ import annotations

from trajectory_lib.reporting.report import build_report


def _stats(accepted: int) -> dict:
    return {"apple": {"lines": accepted + 3, "blank_lines": 1, "accepted": accepted, "quarantined": 1, "duplicates": 1,
                      "capped": 0, "quarantine_reasons": {"invalid_json": 1}, "source_file": "apple.ndjson",
                      "source_sha256": "0" * 64}}


def _batches(valid: int, rejected: int) -> dict:
    return {"apple": [{"batch": 0, "planned": valid + rejected, "valid": valid, "rejected": rejected, "transits": 0,
                       "transits_ompl": 0, "vertices_dropped": 0, "drawings_with_dropped_vertices": 0,
                       "rejection_reasons": {"ik_failed": rejected} if rejected else {}, "max_tip_error": 1e-4,
                       "path": "batch-0000.npz"}]}


def test_counts_reconcile_with_augmented_copies_and_fail_when_one_is_missing():
    ok = build_report("simplified", "src", "fp", _stats(8), {}, {"apple": 32}, _batches(31, 1), augment=3)
    assert ok["reconciles"] and ok["augment"] == 3
    assert ok["categories"]["apple"]["augmented_copies"] == 24 and ok["totals"]["augmented_copies"] == 24
    plain = build_report("simplified", "src", "fp", _stats(8), {}, {"apple": 8}, _batches(8, 0))
    assert plain["reconciles"] and plain["categories"]["apple"]["augmented_copies"] == 0
    # a copy that never became waypoints, or a trajectory that was lost, breaks the reconciliation
    assert not build_report("simplified", "src", "fp", _stats(8), {}, {"apple": 31}, _batches(30, 1), augment=3)["reconciles"]
    assert not build_report("simplified", "src", "fp", _stats(8), {}, {"apple": 32}, _batches(30, 1), augment=3)["reconciles"]
    assert not build_report("simplified", "src", "fp", _stats(8), {}, {"apple": 32}, _batches(31, 1), augment=2)["reconciles"]
