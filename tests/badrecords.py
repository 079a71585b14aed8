"""Bad records made from real Quick, Draw! lines: one or more per defect class of SPEC 1.

``make_bad_file`` writes a file mixing real good lines with mutated ones and returns what the
parser must report, so tests compare exact counts and reasons.
"""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path


def make_bad_file(real_file: Path, out: Path, category: str, max_line_bytes: int) -> dict:
    lines = real_file.read_bytes().splitlines()
    good = [json.loads(l) for l in lines[:12]]
    base = good[0]

    def mutate(**changes) -> bytes:
        rec = dict(base)
        for k, v in changes.items():
            if v is _DROP:
                rec.pop(k)
            else:
                rec[k] = v
        return json.dumps(rec).encode()

    first_stroke = base["drawing"][0]
    bad: list[tuple[bytes, str]] = [
        (mutate(padding="x" * (max_line_bytes + 10)), "line_too_long"),
        (b"\xff\xfe{\"word\": 1}", "invalid_encoding"),
        (lines[1][: len(lines[1]) // 2], "invalid_json"),
        (b"[1, 2, 3]", "not_an_object"),
        (b"\"just a string\"", "not_an_object"),
        (mutate(drawing=_DROP), "missing_key"),
        (mutate(key_id=_DROP), "missing_key"),
        (mutate(word=_DROP), "missing_key"),
        (mutate(word=5), "wrong_type"),
        (mutate(key_id=True), "wrong_type"),
        (mutate(drawing="not a list"), "wrong_type"),
        (mutate(recognized="yes"), "wrong_type"),
        (mutate(drawing=[[["1", "2"], [3, 4]]]), "wrong_type"),
        (mutate(word="banana"), "word_mismatch"),
        (mutate(drawing=[]), "empty_drawing"),
        (mutate(drawing=[[[], []]]), "empty_drawing"),
        (mutate(drawing=[[first_stroke[0], first_stroke[1], first_stroke[1]]]), "malformed_stroke"),
        (mutate(drawing=[5]), "malformed_stroke"),
        (mutate(drawing=[[first_stroke[0] + [7], first_stroke[1]]]), "unequal_lengths"),
        (json.dumps(base).replace(f"[[[{first_stroke[0][0]},", "[[[NaN,", 1).encode(), "non_finite"),
        (json.dumps(base).replace(f"[[[{first_stroke[0][0]},", "[[[1e999,", 1).encode(), "non_finite"),
        (mutate(drawing=[[[0, 300], [0, 10]]]), "out_of_range"),
        (mutate(drawing=[[[0, -1], [0, 10]]]), "out_of_range"),
        (mutate(drawing=[[[5], [5]], [[5, 5], [5, 5]]]), "single_point"),
        (mutate(drawing=[[[0, 10 ** 400], [0, 10]]]), "out_of_range"),  # overflows a float
        (mutate(drawing=[[[0, 1], [0, 10]]]).replace(b"[0, 1]", b"[0, 1" + b"0" * 5000 + b"]"), "invalid_json"),
        (mutate(key_id="\ud800"), "invalid_encoding"),  # a lone surrogate: not UTF-8
        (mutate(countrycode="\udfff"), "invalid_encoding"),
    ]
    # Give every mutated record a fresh key_id so none is mistaken for a duplicate.
    body: list[bytes] = [l for l in lines[:12]]
    for i, (raw, _) in enumerate(bad):
        body.append(raw.replace(base["key_id"].encode(), f"9{i:015d}".encode()) if b"key_id" in raw else raw)
    body.insert(5, b"")  # a blank line
    body.append(lines[2])  # duplicate key_ids of real good lines
    body.append(lines[3])
    out.write_bytes(b"\n".join(body) + b"\n")
    return {
        "lines": len(body), "blank_lines": 1, "accepted": 12, "duplicates": 2,
        "quarantined": len(bad), "capped": 0,
        "quarantine_reasons": dict(Counter(reason for _, reason in bad)),
        "good_key_ids": [str(g["key_id"]) for g in good],
    }


class _Drop:
    pass


_DROP = _Drop()
