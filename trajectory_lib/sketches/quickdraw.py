"""Quick, Draw! download, parsing and quarantine: the only network code of the project.

Formats (SPEC 1), each defined once here:

* **simplified** record: ``{"word", "countrycode", "timestamp", "recognized", "key_id",
  "drawing"}`` with ``drawing = [[xs, ys], ...]`` (one entry per stroke), numbers in 0..255,
  x to the right, y downwards. ``word``, ``key_id`` and ``drawing`` are required.
* **raw** record: same keys, ``drawing = [[xs, ys, ts], ...]`` in pixels of any range, ``ts`` ms.
  Normalised here to the simplified frame: aligned to the top-left, scaled uniformly so the
  larger extent spans 0..255, then Ramer-Douglas-Peucker with epsilon 2.0 (as Google did).

Every line is untrusted. A bad record is *quarantined* (source file, line number, reason,
original line) and parsing goes on; a bad *file* (missing, gzip, binary, empty, not ndjson)
raises :class:`BadSourceFileError` naming the file. Counts always reconcile::

    lines = accepted + quarantined + duplicates + capped + blank_lines

Single-point strokes inside a drawing are kept (a dot); a drawing with no extent at all
(every point identical) is quarantined as ``single_point`` because it cannot be scaled.
"""

from __future__ import annotations

import hashlib
import heapq
import json
import math
import os
import shutil
import time
import urllib.parse
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from enum import StrEnum
from importlib import resources
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np

import requests

from trajectory_lib.core.fileio import sha256_file
from trajectory_lib.core.hashing import CAP_DOMAIN, key_hash64

DEFAULT_BASE_URL = "https://storage.googleapis.com/quickdraw_dataset/full"
FORMATS = ("simplified", "raw")
SIMPLIFIED_MAX = 255.0
RAW_ABS_MAX = 1e7  # raw pixel coordinates and times beyond this are not plausible input
QUARANTINE_ORIGINAL_MAX = 4096  # bytes of an offending line kept verbatim in the quarantine


# --------------------------------------------------------------------------- categories


def quickdraw_categories() -> frozenset[str]:
    """The 345 official category names (googlecreativelab/quickdraw-dataset categories.txt)."""
    text = resources.files("trajectory_lib").joinpath("resources/quickdraw_categories.txt").read_text("utf-8")
    return frozenset(line.strip() for line in text.splitlines() if line.strip())


class InvalidCategoryError(ValueError):
    """A category name that is not a Quick, Draw! category (or could escape a folder)."""


def check_category(name: str) -> str:
    if not isinstance(name, str) or not name:
        raise InvalidCategoryError(f"category name must be a non-empty string, got {name!r}")
    if "/" in name or "\\" in name or "\x00" in name or name in {".", ".."}:
        raise InvalidCategoryError(f"category name {name!r} contains a path separator")
    if name not in quickdraw_categories():
        raise InvalidCategoryError(f"{name!r} is not a Quick, Draw! category "
                                   "(see trajectory_lib/resources/quickdraw_categories.txt)")
    return name


def sample_source() -> Path:
    """Folder of the embedded real sample (8 task categories, both formats, CC BY 4.0)."""
    return Path(str(resources.files("trajectory_lib").joinpath("sample_data/quickdraw")))


# --------------------------------------------------------------------------- download


class DownloadError(RuntimeError):
    """The download failed for good (after retries where retrying makes sense)."""


class SourceNotFoundError(DownloadError):
    """The source has no file for this category (HTTP 404 or missing local file)."""


class _Retryable(Exception):
    pass


@dataclass(frozen=True)
class DownloadResult:
    path: Path
    url: str
    bytes: int
    attempts: int
    resumed: bool


def is_remote(source: str) -> bool:
    return source.startswith(("http://", "https://"))


def category_url(source: str, fmt: str, category: str) -> str:
    """``{source}/{fmt}/{category}.ndjson`` (URL-encoded), or ``{source}/{category}.ndjson``
    when the source already ends with the format folder."""
    check_category(category)
    base = source.rstrip("/")
    if not base.endswith("/" + fmt):
        base = f"{base}/{fmt}"
    return f"{base}/{urllib.parse.quote(category)}.ndjson"


def local_source_root(source: str | os.PathLike[str]) -> Path:
    """The local folder or file a non-HTTP source names (a path or a ``file://`` URL), absolute
    (a relative path is taken from the working directory: ``--source ../data`` works)."""
    s = str(source)
    if s.startswith("file://"):
        s = urllib.parse.unquote(urllib.parse.urlparse(s).path)
    return Path(s).expanduser().absolute()


def local_source_file(source: str | os.PathLike[str], fmt: str, category: str) -> Path:
    """Resolve a local folder (``DIR/{fmt}/{cat}.ndjson`` or flat ``DIR/{cat}.ndjson``),
    a ``file://`` URL of such a folder, or a single file."""
    check_category(category)
    root = local_source_root(source)
    if root.is_file():
        if root.stem != category:
            raise SourceNotFoundError(f"source {root} is the file of {root.stem!r}, not of {category!r}")
        return root
    for candidate in (root / fmt / f"{category}.ndjson", root / f"{category}.ndjson"):
        if candidate.is_file():
            return candidate
    raise SourceNotFoundError(f"no {fmt} file for {category!r} under {root} "
                              f"(looked for {root / fmt / (category + '.ndjson')} and {root / (category + '.ndjson')})")


def remote_fingerprint(url: str, timeout: float = 10.0) -> str:
    """ETag / Last-Modified / length of a remote file, for cache keys; '' when unreachable."""
    try:
        r = requests.head(url, timeout=timeout, allow_redirects=True,
                          headers={"Accept-Encoding": "identity"})
    except requests.RequestException:
        return ""
    if r.status_code != 200:
        return ""
    return "|".join(r.headers.get(h, "") for h in ("ETag", "Last-Modified", "Content-Length"))


def download_category(source: str, fmt: str, category: str, dest: Path, *,
                      timeout: float = 30.0, retries: int = 5, backoff: float = 0.5,
                      progress: Callable[[int, int | None], None] | None = None) -> DownloadResult:
    """Fetch one category file to ``dest`` atomically (``dest.part`` then rename).

    HTTP(S): resumes an interrupted ``.part`` with a Range + If-Range request, retries 5xx, timeouts and
    dropped connections with exponential backoff, verifies the length against the server's.
    Local folder / ``file://``: copied the same way, length verified.
    """
    if fmt not in FORMATS:
        raise ValueError(f"format must be one of {FORMATS}, not {fmt!r}")
    check_category(category)
    dest = Path(dest)
    dest.parent.mkdir(parents=True, exist_ok=True)
    part = dest.with_name(dest.name + ".part")
    if not is_remote(source):
        src = local_source_file(source, fmt, category)
        shutil.copyfile(src, part)
        if part.stat().st_size != src.stat().st_size:
            raise DownloadError(f"copy of {src} is incomplete")
        os.replace(part, dest)
        return DownloadResult(dest, src.as_uri(), dest.stat().st_size, 1, False)
    return _download_http(category_url(source, fmt, category), dest, part, timeout=timeout,
                          retries=retries, backoff=backoff, progress=progress)


def _download_http(url: str, dest: Path, part: Path, *, timeout: float, retries: int,
                   backoff: float, progress: Callable[[int, int | None], None] | None) -> DownloadResult:
    resumed = False
    last_error = ""
    # The validator (ETag, else Last-Modified) of the response that began the .part sits beside
    # it; a resume sends it as If-Range, so a file changed on the server comes back whole (200)
    # instead of being spliced onto the old prefix. A .part without one is started over.
    validator = part.with_name(part.name + ".validator")
    for attempt in range(1, retries + 2):
        offset = part.stat().st_size if part.exists() else 0
        if offset and not validator.is_file():
            part.unlink()
            offset = 0
        headers = {"Accept-Encoding": "identity"}
        if offset:
            headers["Range"] = f"bytes={offset}-"
            headers["If-Range"] = validator.read_text()
        try:
            with requests.get(url, stream=True, timeout=timeout, headers=headers) as r:
                if r.status_code == 404:
                    raise SourceNotFoundError(f"{url}: HTTP 404 (no such category file)")
                if r.status_code == 416 and offset:
                    part.unlink()  # our partial file is not a prefix of theirs: start over
                    raise _Retryable("HTTP 416 on resume")
                if r.status_code >= 500 or r.status_code == 429:
                    raise _Retryable(f"HTTP {r.status_code}")
                if r.status_code == 206 and offset:
                    start, total = _parse_content_range(r.headers.get("Content-Range", ""))
                    if start != offset:
                        part.unlink()
                        raise _Retryable(f"server resumed at {start}, expected {offset}")
                    mode, resumed = "ab", True
                elif r.status_code == 200:
                    total = _int_or_none(r.headers.get("Content-Length"))
                    mode, offset = "wb", 0
                    tag = r.headers.get("ETag") or r.headers.get("Last-Modified")
                    if tag:
                        validator.write_text(tag)
                    else:
                        validator.unlink(missing_ok=True)
                else:
                    raise DownloadError(f"{url}: HTTP {r.status_code}")
                written = offset
                with open(part, mode) as fh:
                    for chunk in r.iter_content(chunk_size=1 << 14):
                        fh.write(chunk)
                        written += len(chunk)
                        if progress:
                            progress(written, total)
            size = part.stat().st_size
            if total is not None and size != total:
                raise _Retryable(f"incomplete: {size} of {total} bytes")
            os.replace(part, dest)
            validator.unlink(missing_ok=True)
            return DownloadResult(dest, url, size, attempt, resumed)
        except (_Retryable, requests.Timeout, requests.ConnectionError,
                requests.exceptions.ChunkedEncodingError) as exc:
            last_error = f"{type(exc).__name__}: {exc}"
            if attempt <= retries:
                time.sleep(backoff * 2 ** (attempt - 1))
    raise DownloadError(f"{url}: gave up after {retries + 1} attempts ({last_error})")


def _parse_content_range(value: str) -> tuple[int, int | None]:
    # "bytes 100-199/200"
    try:
        unit, rest = value.split(" ", 1)
        span, total = rest.split("/", 1)
        start = int(span.split("-", 1)[0])
        return start, (None if total == "*" else int(total))
    except ValueError:
        raise _Retryable(f"bad Content-Range {value!r}") from None


def _int_or_none(v: str | None) -> int | None:
    return int(v) if v is not None and v.isdigit() else None


# --------------------------------------------------------------------------- parsing


class Reason(StrEnum):
    """Why a record was quarantined (one code per class of defect, SPEC 1)."""

    LINE_TOO_LONG = "line_too_long"
    INVALID_ENCODING = "invalid_encoding"
    INVALID_JSON = "invalid_json"
    NOT_AN_OBJECT = "not_an_object"
    MISSING_KEY = "missing_key"
    WRONG_TYPE = "wrong_type"
    WORD_MISMATCH = "word_mismatch"
    EMPTY_DRAWING = "empty_drawing"
    MALFORMED_STROKE = "malformed_stroke"
    UNEQUAL_LENGTHS = "unequal_lengths"
    NON_FINITE = "non_finite"
    OUT_OF_RANGE = "out_of_range"
    SINGLE_POINT = "single_point"
    DUPLICATE_KEY_ID = "duplicate_key_id"  # counted as `duplicates`, not `quarantined`


class BadSourceFileError(ValueError):
    """The whole file is unusable; the message names it."""


class RecordError(ValueError):
    def __init__(self, reason: Reason, detail: str):
        super().__init__(f"{reason}: {detail}")
        self.reason = reason
        self.detail = detail
        self.obj: Any = None  # the decoded JSON value, when there was one (parse_record)


@dataclass(frozen=True)
class Drawing:
    """One accepted drawing in the simplified frame (x right, y down, 0..255)."""

    key_id: str
    word: str
    strokes: tuple[np.ndarray, ...]  # each (n, 2) float64, n >= 1
    countrycode: str | None = None
    recognized: bool | None = None
    timestamp: str | None = None

    def to_json(self) -> str:
        drawing = [[_compact(s[:, 0]), _compact(s[:, 1])] for s in self.strokes]
        return json.dumps({"word": self.word, "countrycode": self.countrycode,
                           "timestamp": self.timestamp, "recognized": self.recognized,
                           "key_id": self.key_id, "drawing": drawing}, separators=(",", ":"))

    @classmethod
    def from_json(cls, line: str | bytes) -> "Drawing":
        r = json.loads(line)
        strokes = tuple(np.column_stack([np.asarray(xs, float), np.asarray(ys, float)])
                        for xs, ys in r["drawing"])
        return cls(key_id=r["key_id"], word=r["word"], strokes=strokes, countrycode=r.get("countrycode"),
                   recognized=r.get("recognized"), timestamp=r.get("timestamp"))


def _compact(a: np.ndarray) -> list[float | int]:
    return [int(v) if float(v).is_integer() else round(float(v), 3) for v in a]


def _utf8_ok(s: str) -> bool:
    try:
        s.encode("utf-8")
    except UnicodeEncodeError:
        return False
    return True


def _reject_constant(name: str) -> float:
    raise RecordError(Reason.NON_FINITE, f"JSON constant {name} is not a finite number")


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def validate_record(obj: Any, fmt: str, category: str | None, rdp_epsilon: float = 2.0) -> Drawing:
    """Check one decoded record; return it normalised to the simplified frame or raise RecordError."""
    if not isinstance(obj, dict):
        raise RecordError(Reason.NOT_AN_OBJECT, f"record is a JSON {type(obj).__name__}, not an object")
    for key in ("word", "key_id", "drawing"):
        if key not in obj:
            raise RecordError(Reason.MISSING_KEY, f"required key {key!r} is missing")
    word, key_id, drawing = obj["word"], obj["key_id"], obj["drawing"]
    if not isinstance(word, str) or not word:
        raise RecordError(Reason.WRONG_TYPE, "word must be a non-empty string")
    if isinstance(key_id, bool) or not isinstance(key_id, (str, int)) or str(key_id) == "":
        raise RecordError(Reason.WRONG_TYPE, "key_id must be a non-empty string or integer")
    for key, types in (("countrycode", (str,)), ("timestamp", (str,)), ("recognized", (bool,))):
        if obj.get(key) is not None and not isinstance(obj[key], types):
            raise RecordError(Reason.WRONG_TYPE, f"{key} has type {type(obj[key]).__name__}")
    for key in ("word", "key_id", "countrycode", "timestamp"):
        if isinstance(obj.get(key), str) and not _utf8_ok(obj[key]):
            raise RecordError(Reason.INVALID_ENCODING, f"{key} holds a lone surrogate (not UTF-8)")
    if category is not None and word != category:
        raise RecordError(Reason.WORD_MISMATCH, f"word {word!r} in the file of category {category!r}")
    if not isinstance(drawing, list):
        raise RecordError(Reason.WRONG_TYPE, "drawing must be a list of strokes")
    if not drawing:
        raise RecordError(Reason.EMPTY_DRAWING, "drawing has no strokes")
    n_axes = 2 if fmt == "simplified" else 3
    strokes: list[np.ndarray] = []
    for i, stroke in enumerate(drawing):
        if not isinstance(stroke, list) or len(stroke) != n_axes or not all(isinstance(a, list) for a in stroke):
            raise RecordError(Reason.MALFORMED_STROKE, f"stroke {i} is not {n_axes} lists ({'xs, ys' if n_axes == 2 else 'xs, ys, ts'})")
        lengths = {len(a) for a in stroke}
        if len(lengths) != 1:
            raise RecordError(Reason.UNEQUAL_LENGTHS, f"stroke {i} has axis lengths {[len(a) for a in stroke]}")
        if lengths == {0}:
            raise RecordError(Reason.EMPTY_DRAWING, f"stroke {i} has no points")
        for axis in stroke:
            for v in axis:
                if not _is_number(v):
                    raise RecordError(Reason.WRONG_TYPE, f"stroke {i} holds a {type(v).__name__}, not a number")
        arr = np.asarray(stroke[:2], dtype=float).T  # (n, 2)
        if not np.isfinite(arr).all() or not all(math.isfinite(t) for t in (stroke[2] if n_axes == 3 else ())):
            raise RecordError(Reason.NON_FINITE, f"stroke {i} has a non-finite number")
        if fmt == "simplified":
            if arr.min() < 0 or arr.max() > SIMPLIFIED_MAX:
                raise RecordError(Reason.OUT_OF_RANGE, f"stroke {i} leaves 0..255 ({arr.min():g}..{arr.max():g})")
        else:
            if np.abs(arr).max() > RAW_ABS_MAX or any(abs(t) > RAW_ABS_MAX for t in stroke[2]):
                raise RecordError(Reason.OUT_OF_RANGE, f"stroke {i} has a magnitude above {RAW_ABS_MAX:g}")
        strokes.append(arr)
    all_points = np.concatenate(strokes)
    if np.ptp(all_points, axis=0).max() == 0:
        raise RecordError(Reason.SINGLE_POINT, "every point of the drawing is the same point")
    if fmt == "raw":
        strokes = normalise_raw(strokes, rdp_epsilon)
    return Drawing(key_id=str(key_id), word=word, strokes=tuple(strokes),
                   countrycode=obj.get("countrycode"), recognized=obj.get("recognized"),
                   timestamp=obj.get("timestamp"))


def normalise_raw(strokes: list[np.ndarray], epsilon: float = 2.0) -> list[np.ndarray]:
    """Raw pixels -> simplified frame: shift to the top-left, scale the larger extent to 255,
    then RDP-simplify each stroke (Quick, Draw! README, 'simplified drawing files')."""
    pts = np.concatenate(strokes)
    lo = pts.min(axis=0)
    scale = SIMPLIFIED_MAX / np.ptp(pts, axis=0).max()
    return [rdp((s - lo) * scale, epsilon) for s in strokes]


def rdp(points: np.ndarray, epsilon: float) -> np.ndarray:
    """Ramer-Douglas-Peucker polyline simplification (iterative, keeps both end points)."""
    n = len(points)
    if n < 3 or epsilon <= 0:
        return points.copy()
    keep = np.zeros(n, dtype=bool)
    keep[0] = keep[-1] = True
    stack = [(0, n - 1)]
    while stack:
        i, j = stack.pop()
        if j - i < 2:
            continue
        a, b = points[i], points[j]
        seg = b - a
        rel = points[i + 1:j] - a
        seg_len = math.hypot(seg[0], seg[1])
        if seg_len == 0:
            dist = np.hypot(rel[:, 0], rel[:, 1])
        else:
            dist = np.abs(seg[0] * rel[:, 1] - seg[1] * rel[:, 0]) / seg_len
        k = int(np.argmax(dist))
        if dist[k] > epsilon:
            m = i + 1 + k
            keep[m] = True
            stack.extend([(i, m), (m, j)])
    return points[keep]


@dataclass
class IngestStats:
    category: str
    format: str
    source_file: str
    source_sha256: str
    lines: int = 0
    blank_lines: int = 0
    accepted: int = 0
    quarantined: int = 0
    duplicates: int = 0
    capped: int = 0
    quarantine_reasons: dict[str, int] = field(default_factory=dict)

    def reconciles(self) -> bool:
        return self.lines == (self.accepted + self.quarantined + self.duplicates
                              + self.capped + self.blank_lines)

    def to_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)


def _iter_lines(fh: BinaryIO, max_bytes: int) -> Iterator[tuple[int, bytes, bool]]:
    """Yield (line_no, line, too_long); a too-long line yields only its first max_bytes bytes
    and the rest is skipped without being held in memory."""
    line_no = 0
    while True:
        line = fh.readline(max_bytes + 1)
        if not line:
            return
        line_no += 1
        if len(line) > max_bytes and not line.endswith(b"\n"):
            head = line
            while line and not line.endswith(b"\n"):
                line = fh.readline(1 << 20)
            yield line_no, head[:max_bytes], True
        else:
            yield line_no, line, False


def check_source_file(path: Path) -> None:
    """File-level checks before parsing: exists, not empty, not gzip, not binary."""
    if not path.is_file():
        raise BadSourceFileError(f"{path}: file not found")
    if path.stat().st_size == 0:
        raise BadSourceFileError(f"{path}: file is empty")
    with open(path, "rb") as fh:
        head = fh.read(4096)
    if head[:2] == b"\x1f\x8b":
        raise BadSourceFileError(f"{path}: file is gzip-compressed, not ndjson (gunzip it first)")
    if b"\x00" in head:
        raise BadSourceFileError(f"{path}: file is binary, not ndjson")
    if not head.strip():
        raise BadSourceFileError(f"{path}: file holds only whitespace")
    first = head.lstrip()[:1]
    if first in (b"<",):
        raise BadSourceFileError(f"{path}: file looks like HTML/XML, not ndjson")


def key_rank(key_id: str) -> int:
    """Deterministic rank for the per-class cap: the smallest ranks are kept, so adding data
    only ever swaps in new drawings, never reshuffles the old choice. Its own hash domain,
    independent of the split's (core/hashing.py)."""
    return key_hash64(CAP_DOMAIN, key_id)


def parse_record(line: bytes, fmt: str, category: str, rdp_epsilon: float) -> tuple[Any, Drawing]:
    """(the decoded JSON value, the validated drawing) of one non-blank line; RecordError with
    the reason otherwise (its ``obj`` is the decoded value, None when the line is not JSON)."""
    obj: Any = None
    try:
        try:
            text = line.decode("utf-8")
        except UnicodeDecodeError as exc:
            raise RecordError(Reason.INVALID_ENCODING, str(exc)) from None
        try:
            obj = json.loads(text, parse_constant=_reject_constant)
        except RecordError:
            raise  # NaN / Infinity, from _reject_constant
        except (json.JSONDecodeError, ValueError) as exc:  # ValueError: ints over 4300 digits
            raise RecordError(Reason.INVALID_JSON, str(exc)) from None
        except RecursionError:
            raise RecordError(Reason.INVALID_JSON, "nesting too deep") from None
        try:
            return obj, validate_record(obj, fmt, category, rdp_epsilon)
        except OverflowError as exc:  # an integer too large for a float
            raise RecordError(Reason.OUT_OF_RANGE, f"number too large: {exc}") from None
    except RecordError as err:
        err.obj = obj
        raise


class _QuarantineWriter:
    """Appends one JSON line per refused record: source, line, reason, detail, key_id and the
    original line (cut at QUARANTINE_ORIGINAL_MAX bytes, with its sha256)."""

    def __init__(self, fh: Any, source: Path):
        self.fh, self.source = fh, str(source)

    def __call__(self, line_no: int, raw: bytes, reason: Reason, detail: str, key_id: str | None = None,
                 truncated: bool = False) -> None:
        raw = raw.rstrip(b"\r\n")
        self.fh.write(json.dumps({
            "source": self.source, "line": line_no, "reason": str(reason), "detail": detail, "key_id": key_id,
            "original": raw[:QUARANTINE_ORIGINAL_MAX].decode("utf-8", "replace"),
            "original_truncated": truncated or len(raw) > QUARANTINE_ORIGINAL_MAX,
            "original_sha256": hashlib.sha256(raw).hexdigest()}) + "\n")


class _Cap:
    """The ``per_class`` drawings of smallest key rank (core/hashing.py) seen so far, O(per_class)
    memory: a max-heap by rank through negation, (-rank, line_no, json)."""

    def __init__(self, per_class: int | None):
        self.per_class, self.kept = per_class, []  # type: ignore[var-annotated]

    def offer(self, drawing: Drawing, line_no: int) -> None:
        item = (-key_rank(drawing.key_id), line_no, drawing.to_json())
        if self.per_class is None or len(self.kept) < self.per_class:
            heapq.heappush(self.kept, item)
        else:
            heapq.heappushpop(self.kept, item)  # drops the largest rank

    def in_file_order(self) -> list[str]:
        return [js for _, _, js in sorted(self.kept, key=lambda t: t[1])]


def ingest_file(path: str | os.PathLike[str], fmt: str, category: str, *, drawings_out: Path,
                quarantine_out: Path, per_class: int | None = None, max_line_bytes: int = 1_000_000,
                rdp_epsilon: float = 2.0,
                progress: Callable[[int], None] | None = None) -> IngestStats:
    """Stream-validate one category file; write accepted drawings and the quarantine.

    Outputs are written under temporary names and renamed at the end, so a failure never
    leaves a partial output that looks complete. Memory is O(per_class) records.
    """
    path = Path(path)
    check_source_file(path)
    stats = IngestStats(category=category, format=fmt, source_file=str(path), source_sha256=sha256_file(path))
    reasons: Counter[str] = Counter()
    seen: set[str] = set()
    cap = _Cap(per_class)
    object_lines = valid_unique = 0
    q_tmp = quarantine_out.with_name(quarantine_out.name + ".tmp")
    d_tmp = drawings_out.with_name(drawings_out.name + ".tmp")
    quarantine_out.parent.mkdir(parents=True, exist_ok=True)
    drawings_out.parent.mkdir(parents=True, exist_ok=True)
    try:
        with open(path, "rb") as fh, open(q_tmp, "w", encoding="utf-8") as qf:
            quarantine = _QuarantineWriter(qf, path)
            for line_no, raw, too_long in _iter_lines(fh, max_line_bytes):
                stats.lines += 1
                if progress and line_no % 1000 == 0:
                    progress(line_no)
                if too_long:
                    stats.quarantined += 1
                    reasons[Reason.LINE_TOO_LONG] += 1
                    quarantine(line_no, raw, Reason.LINE_TOO_LONG, f"line longer than {max_line_bytes} bytes", truncated=True)
                    continue
                stripped = raw.strip()
                if not stripped:
                    stats.blank_lines += 1
                    continue
                try:
                    obj, drawing = parse_record(stripped, fmt, category, rdp_epsilon)
                except RecordError as err:
                    object_lines += isinstance(err.obj, dict)
                    stats.quarantined += 1
                    reasons[err.reason] += 1
                    kid = err.obj.get("key_id") if isinstance(err.obj, dict) else None
                    quarantine(line_no, raw, err.reason, err.detail, str(kid) if isinstance(kid, (str, int)) else None)
                    continue
                object_lines += 1
                if drawing.key_id in seen:
                    stats.duplicates += 1
                    quarantine(line_no, raw, Reason.DUPLICATE_KEY_ID, "key_id seen earlier in this file", drawing.key_id)
                    continue
                seen.add(drawing.key_id)
                valid_unique += 1
                cap.offer(drawing, line_no)
        if stats.lines - stats.blank_lines > 0 and object_lines == 0:
            raise BadSourceFileError(f"{path}: not ndjson (no line is a JSON object; "
                                     f"{stats.lines} lines, first reason {reasons.most_common(1)[0][0]})")
        kept = cap.in_file_order()
        stats.capped, stats.accepted = valid_unique - len(kept), len(kept)
        stats.quarantine_reasons = dict(sorted(reasons.items()))
        with open(d_tmp, "w", encoding="utf-8") as df:
            df.writelines(js + "\n" for js in kept)
        os.replace(d_tmp, drawings_out)
        os.replace(q_tmp, quarantine_out)
    finally:
        for tmp in (q_tmp, d_tmp):
            if tmp.exists():
                tmp.unlink()
    assert stats.reconciles(), stats
    return stats


def read_drawings(path: str | os.PathLike[str]) -> Iterator[Drawing]:
    """Stream the accepted drawings written by :func:`ingest_file`."""
    with open(path, "rb") as fh:
        for line in fh:
            if line.strip():
                yield Drawing.from_json(line)

