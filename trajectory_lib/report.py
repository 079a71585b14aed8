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
          "waypoint_drawings": int        # drawings turned into canvas waypoints
        }
      },
      "totals": {same integer counts summed over the ok categories},
      "reconciles": bool                  # lines == accepted + quarantined + duplicates + capped + blank_lines
    }
"""

from __future__ import annotations

import json
import os
from collections import Counter
from pathlib import Path
from typing import Any

from trajectory_lib import __version__

COUNT_KEYS = ("lines", "blank_lines", "accepted", "quarantined", "duplicates", "capped")


def build_report(fmt: str, source: str, config_fingerprint: str, stats: dict[str, dict[str, Any]],
                 failures: dict[str, str], waypoint_counts: dict[str, int]) -> dict[str, Any]:
    categories: dict[str, Any] = {}
    totals: Counter[str] = Counter()
    reasons: Counter[str] = Counter()
    for cat in sorted(set(stats) | set(failures)):
        if cat in failures:
            categories[cat] = {"status": "failed", "error": failures[cat]}
            continue
        s = {k: stats[cat][k] for k in (*COUNT_KEYS, "quarantine_reasons", "source_file", "source_sha256")}
        s["waypoint_drawings"] = waypoint_counts.get(cat, 0)
        categories[cat] = {"status": "ok", **s}
        totals.update({k: s[k] for k in (*COUNT_KEYS, "waypoint_drawings")})
        reasons.update(s["quarantine_reasons"])
    total = {k: totals.get(k, 0) for k in (*COUNT_KEYS, "waypoint_drawings")}
    total["quarantine_reasons"] = dict(sorted(reasons.items()))
    reconciles = all(reconciles_counts(c) for c in categories.values() if c["status"] == "ok")
    return {"format": fmt, "source": source, "config_fingerprint": config_fingerprint,
            "code_version": __version__, "categories": categories, "totals": total,
            "reconciles": reconciles}


def reconciles_counts(c: dict[str, Any]) -> bool:
    return c["lines"] == c["accepted"] + c["quarantined"] + c["duplicates"] + c["capped"] + c["blank_lines"]


def write_json_atomic(obj: Any, path: str | os.PathLike[str]) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(obj, indent=2, sort_keys=False) + "\n")
    os.replace(tmp, path)
    return path
