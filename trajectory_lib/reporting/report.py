"""The build report: per-category counts of build-dataset, as JSON (``build_report`` in the catalog).

Schema::

    {
      "format": "simplified" | "raw",
      "source": str,                      # base URL or folder the files came from
      "config_fingerprint": str,          # RunConfig.fingerprint()
      "code_version": str,
      "categories": {
        "<category>": {
          "status": "ok" | "failed",
          "error": str,                   # only when failed: the message, naming the file
          "lines", "blank_lines", "accepted", "quarantined", "duplicates", "capped": int,
          "quarantine_reasons": {reason: int},
          "source_file": str, "source_sha256": str,
          "waypoint_drawings": int,       # drawings turned into canvas waypoints: accepted x (1 + augment)
          "augmented_copies": int,        # of them, augmented copies (accepted x augment)
          "planned": int,                 # trajectories made (then validated)
          "valid": int, "rejected": int,  # waypoint_drawings = valid + rejected
          "rejection_reasons": {reason: int},
          "transits": int, "transits_ompl": int,
          "vertices_dropped": int,        # stroke vertices of valid drawings that are not samples
          "drawings_with_dropped_vertices": int,  # (a stroke with more vertices than samples)
          "max_tip_error_mm": float,      # over the valid trajectories (pybullet)
          "trajectory_batches": [path, ...]
        }
      },
      "totals": {same integer counts summed over the ok categories},
      "augment": int,                     # copies per accepted drawing (--augment K)
      "reconciles": bool,                 # lines == accepted + quarantined + duplicates + capped + blank_lines,
                                          # waypoint_drawings == accepted x (1 + augment) == valid + rejected
      "dataset": {"published": true, "manifest", "dataset_version", "n_trajectories", "n_shards"}
               | {"published": false, "reason" | "error": str, "previous_version": str | null}
                                          # a build with a failed category publishes nothing
    }
"""

from __future__ import annotations

from collections import Counter
from typing import Any

from trajectory_lib import __version__

COUNT_KEYS = ("lines", "blank_lines", "accepted", "quarantined", "duplicates", "capped")


TRAJECTORY_KEYS = ("planned", "valid", "rejected", "transits", "transits_ompl", "vertices_dropped",
                   "drawings_with_dropped_vertices")


def build_report(fmt: str, source: str, config_fingerprint: str, stats: dict[str, dict[str, Any]],
                 failures: dict[str, str], waypoint_counts: dict[str, int],
                 trajectories: dict[str, list[dict[str, Any]]] | None = None, augment: int = 0) -> dict[str, Any]:
    categories: dict[str, Any] = {}
    totals: Counter[str] = Counter()
    reasons: Counter[str] = Counter()
    rejections: Counter[str] = Counter()
    for cat in sorted(set(stats) | set(failures)):
        if cat in failures:
            categories[cat] = {"status": "failed", "error": failures[cat]}
            continue
        s = {k: stats[cat][k] for k in (*COUNT_KEYS, "quarantine_reasons", "source_file", "source_sha256")}
        s["waypoint_drawings"] = waypoint_counts.get(cat, 0)
        s["augmented_copies"] = s["waypoint_drawings"] - s["accepted"]
        if trajectories is not None:
            batches = sorted(trajectories.get(cat, []), key=lambda b: b["batch"])
            for k in TRAJECTORY_KEYS:
                s[k] = sum(b.get(k, 0) for b in batches)
            rr: Counter[str] = Counter()
            for b in batches:
                rr.update(b["rejection_reasons"])
            s["rejection_reasons"] = dict(sorted(rr.items()))
            s["max_tip_error_mm"] = max((b["max_tip_error"] for b in batches), default=0.0) * 1e3
            s["trajectory_batches"] = [b["path"] for b in batches]
            rejections.update(rr)
            totals.update({k: s[k] for k in TRAJECTORY_KEYS})
        categories[cat] = {"status": "ok", **s}
        totals.update({k: s[k] for k in (*COUNT_KEYS, "waypoint_drawings", "augmented_copies")})
        reasons.update(s["quarantine_reasons"])
    keys = (*COUNT_KEYS, "waypoint_drawings", "augmented_copies", *(TRAJECTORY_KEYS if trajectories is not None else ()))
    total = {k: totals.get(k, 0) for k in keys}
    total["quarantine_reasons"] = dict(sorted(reasons.items()))
    if trajectories is not None:
        total["rejection_reasons"] = dict(sorted(rejections.items()))
    reconciles = all(reconciles_counts(c, augment) for c in categories.values() if c["status"] == "ok")
    return {"format": fmt, "source": source, "config_fingerprint": config_fingerprint,
            "code_version": __version__, "categories": categories, "totals": total, "augment": augment,
            "reconciles": reconciles}


def reconciles_counts(c: dict[str, Any], augment: int = 0) -> bool:
    """Every line is accounted for, every accepted drawing (and each of its ``augment`` copies)
    became waypoints, and every one of those was planned into a valid or a rejected trajectory."""
    ok = c["lines"] == c["accepted"] + c["quarantined"] + c["duplicates"] + c["capped"] + c["blank_lines"]
    if "waypoint_drawings" in c:
        ok &= c["waypoint_drawings"] == c["accepted"] * (1 + augment)
    if "valid" in c:
        ok &= c["waypoint_drawings"] == c["valid"] + c["rejected"]
    return ok
