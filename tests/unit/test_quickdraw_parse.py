"""Parsing and quarantine on real Quick, Draw! lines and their mutations."""

from __future__ import annotations

import gzip
import json
from pathlib import Path

import numpy as np
import pytest

from tests.badrecords import make_bad_file
from trajectory_lib.sketches import quickdraw as qd


def _ingest(path: Path, tmp: Path, fmt="simplified", category="apple", **kw) -> qd.IngestStats:
    return qd.ingest_file(path, fmt, category, drawings_out=tmp / "d.ndjson", quarantine_out=tmp / "q.jsonl", **kw)


def test_every_bad_record_class_is_quarantined_with_its_reason(sample_dir, tmp_path):
    bad = tmp_path / "apple.ndjson"
    expected = make_bad_file(sample_dir / "simplified" / "apple.ndjson", bad, "apple", max_line_bytes=20_000)
    stats = _ingest(bad, tmp_path, max_line_bytes=20_000)
    for key in ("lines", "blank_lines", "accepted", "quarantined", "duplicates", "capped"):
        assert getattr(stats, key) == expected[key], key
    assert stats.quarantine_reasons == expected["quarantine_reasons"]
    assert set(expected["quarantine_reasons"]) | {"duplicate_key_id"} == set(qd.Reason) - set()
    assert stats.reconciles()
    # Nothing lost: every non-blank line is accepted or in the quarantine, with its line number.
    q = [json.loads(l) for l in (tmp_path / "q.jsonl").read_text().splitlines()]
    accepted = [json.loads(l)["key_id"] for l in (tmp_path / "d.ndjson").read_text().splitlines()]
    assert len(q) + len(accepted) + stats.blank_lines == stats.lines
    assert sorted(accepted) == sorted(expected["good_key_ids"])
    lines = bad.read_bytes().split(b"\n")
    for rec in q:
        assert rec["source"] == str(bad)
        original = lines[rec["line"] - 1]
        if not rec["original_truncated"]:
            assert rec["original"] == original.decode("utf-8", "replace")
    too_long = [r for r in q if r["reason"] == "line_too_long"]
    assert too_long and too_long[0]["original_truncated"] and len(too_long[0]["original"]) <= qd.QUARANTINE_ORIGINAL_MAX


@pytest.mark.parametrize("content, message", [
    (None, "file not found"),
    (b"", "empty"),
    (gzip.compress(b'{"word": "apple"}\n', mtime=0), "gzip"),
    (b"\x00\x01\x02binary", "binary"),
    (b"<html><body>Not found</body></html>\n", "HTML"),
    (b"word,key_id\napple,1\n", "not ndjson"),
    (b"   \n\n", "whitespace"),
])
def test_bad_file_fails_with_a_message_naming_it(tmp_path, content, message):
    path = tmp_path / "apple.ndjson"
    if content is not None:
        path.write_bytes(content)
    with pytest.raises(qd.BadSourceFileError, match=message) as err:
        _ingest(path, tmp_path)
    assert str(path) in str(err.value)
    assert not (tmp_path / "d.ndjson").exists() and not (tmp_path / "q.jsonl").exists()


def test_per_class_cap_is_deterministic_and_stable_when_data_is_added(sample_dir, tmp_path):
    src = sample_dir / "simplified" / "duck.ndjson"
    lines = src.read_bytes().splitlines(keepends=True)
    small, big = tmp_path / "small.ndjson", tmp_path / "big.ndjson"
    small.write_bytes(b"".join(lines[:15]))
    big.write_bytes(b"".join(reversed(lines)))  # more data, other order

    def chosen(path: Path, out: str) -> set[str]:
        d = tmp_path / out
        d.mkdir()
        st = qd.ingest_file(path, "simplified", "duck", drawings_out=d / "d.ndjson", quarantine_out=d / "q.jsonl", per_class=5)
        assert st.accepted == 5 and st.capped == st.lines - 5 and st.reconciles()
        return {json.loads(l)["key_id"] for l in (d / "d.ndjson").read_text().splitlines()}

    a, b = chosen(small, "a"), chosen(big, "b")
    ranks_small = sorted(qd.key_rank(json.loads(l)["key_id"]) for l in lines[:15])
    assert {qd.key_rank(k) for k in a} == set(ranks_small[:5])
    # Adding drawings only swaps in new ones with smaller ranks; old choices never reshuffle.
    assert all(k in b or any(qd.key_rank(n) < qd.key_rank(k) for n in b - a) for k in a)
    assert chosen(small, "c") == a


def test_raw_records_are_normalised_to_the_simplified_frame(sample_dir, tmp_path):
    stats = _ingest(sample_dir / "raw" / "apple.ndjson", tmp_path, fmt="raw")
    assert stats.accepted == stats.lines - stats.quarantined - stats.duplicates - stats.blank_lines
    raw = {str(r["key_id"]): r for r in map(json.loads, (sample_dir / "raw" / "apple.ndjson").read_text().splitlines())}
    for d in qd.read_drawings(tmp_path / "d.ndjson"):
        pts = np.concatenate(d.strokes)
        # Aligned to the top-left and scaled to 0..255, up to what RDP (epsilon 2) drops.
        assert pts.min() >= -1e-9 and pts.max() <= 255 + 1e-9
        assert (pts.min(axis=0) <= 2.0 + 1e-9).all() and pts.max() >= 255 - 2.0
        assert len(d.strokes) == len(raw[d.key_id]["drawing"])
        # RDP keeps every stroke's end points (in the normalised frame).
        r = raw[d.key_id]["drawing"]
        allpts = np.concatenate([np.asarray(s[:2], float).T for s in r])
        lo, scale = allpts.min(0), 255 / np.ptp(allpts, 0).max()
        for s_norm, s_raw in zip(d.strokes, r):
            first = (np.array([s_raw[0][0], s_raw[1][0]]) - lo) * scale
            last = (np.array([s_raw[0][-1], s_raw[1][-1]]) - lo) * scale
            np.testing.assert_allclose(s_norm[0], first, atol=1e-3)
            np.testing.assert_allclose(s_norm[-1], last, atol=1e-3)


def test_rdp_identities():
    line = np.column_stack([np.linspace(0, 10, 50), np.zeros(50)])
    np.testing.assert_array_equal(qd.rdp(line, 0.5), line[[0, -1]])
    zig = np.array([[0, 0], [1, 5], [2, 0], [3, 5], [4, 0]], float)
    np.testing.assert_array_equal(qd.rdp(zig, 1.0), zig)
    # Every dropped point lies within epsilon of the simplified polyline.
    rng = np.random.default_rng(0)
    walk = np.cumsum(rng.normal(size=(200, 2)), axis=0)
    simp = qd.rdp(walk, 2.0)
    for p in walk:
        d = min(_seg_dist(p, a, b) for a, b in zip(simp[:-1], simp[1:]))
        assert d <= 2.0 + 1e-9


def _seg_dist(p, a, b):
    ab = b - a
    t = 0.0 if not ab.any() else np.clip(np.dot(p - a, ab) / np.dot(ab, ab), 0, 1)
    return float(np.linalg.norm(p - (a + t * ab)))


@pytest.mark.parametrize("name", ["banana/../etc", "not a category", "..", "a\\b", ""])
def test_category_names_are_checked(name):
    with pytest.raises(qd.InvalidCategoryError):
        qd.check_category(name)


def test_official_category_list():
    cats = qd.quickdraw_categories()
    assert len(cats) == 345 and {"The Eiffel Tower", "teddy-bear", "apple"} <= cats
    assert qd.category_url("https://x/full", "raw", "The Eiffel Tower") == "https://x/full/raw/The%20Eiffel%20Tower.ndjson"
    assert qd.category_url("https://x/full/raw/", "raw", "apple") == "https://x/full/raw/apple.ndjson"
