"""The downloader against a real HTTP server on 127.0.0.1 serving real Quick, Draw! files."""

from __future__ import annotations

import http.server
import threading
import time
import urllib.parse
from pathlib import Path

import pytest

from trajectory_lib.sketches import quickdraw as qd


class _Handler(http.server.BaseHTTPRequestHandler):
    protocol_version = "HTTP/1.1"
    root: Path
    plan: dict[str, list[str]]
    log: list[tuple[str, str | None]]

    def log_message(self, *args):  # keep test output clean
        pass

    def do_HEAD(self):
        self._serve(head=True)

    def do_GET(self):
        self._serve(head=False)

    def _serve(self, head: bool):
        path = urllib.parse.unquote(self.path)
        self.log.append((path, self.headers.get("Range")))
        behaviour = self.plan.get(path, []).pop(0) if self.plan.get(path) and not head else "ok"
        file = self.root / path.lstrip("/").removeprefix("full/")
        if behaviour == "500":
            return self._send(500, b"boom")
        if behaviour == "sleep":
            time.sleep(1.5)
        if not file.is_file():
            return self._send(404, b"not found")
        data = file.read_bytes()
        etag = f'"{hash(data)}"'
        rng = self.headers.get("Range")
        if rng and not head and self.headers.get("If-Range") in (None, etag):
            start = int(rng.split("=")[1].split("-")[0])
            self.send_response(206)
            self.send_header("Content-Range", f"bytes {start}-{len(data) - 1}/{len(data)}")
            body = data[start:]
        else:
            self.send_response(200)
            body = data
        self.send_header("Content-Length", str(len(body)))
        self.send_header("ETag", etag)
        self.end_headers()
        if head:
            return
        if behaviour in ("cut", "cut_then_change"):
            self.wfile.write(body[: len(body) // 3])
            self.wfile.flush()
            self.close_connection = True
            if behaviour == "cut_then_change":  # the file is replaced on the server meanwhile
                file.write_bytes(data[::-1])
            return
        self.wfile.write(body)

    def _send(self, code: int, body: bytes):
        self.send_response(code)
        self.send_header("Content-Length", str(len(body)))
        self.end_headers()
        self.wfile.write(body)


@pytest.fixture()
def server(sample_dir):
    handler = type("H", (_Handler,), {"root": sample_dir, "plan": {}, "log": []})
    httpd = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    t = threading.Thread(target=httpd.serve_forever, daemon=True)
    t.start()
    yield handler, f"http://127.0.0.1:{httpd.server_address[1]}/full"
    httpd.shutdown()
    httpd.server_close()


def test_plain_download_matches_the_source(server, sample_dir, tmp_path):
    handler, url = server
    res = qd.download_category(url, "simplified", "apple", tmp_path / "apple.ndjson")
    assert (tmp_path / "apple.ndjson").read_bytes() == (sample_dir / "simplified" / "apple.ndjson").read_bytes()
    assert res.attempts == 1 and not res.resumed and not (tmp_path / "apple.ndjson.part").exists()


def test_interrupted_transfer_is_resumed_with_range(server, sample_dir, tmp_path):
    handler, url = server
    handler.plan["/full/raw/apple.ndjson"] = ["cut"]
    res = qd.download_category(url, "raw", "apple", tmp_path / "a.ndjson", backoff=0.01)
    assert (tmp_path / "a.ndjson").read_bytes() == (sample_dir / "raw" / "apple.ndjson").read_bytes()
    assert res.resumed and res.attempts == 2
    ranges = [r for p, r in handler.log if p == "/full/raw/apple.ndjson"]
    assert ranges[0] is None and ranges[1] is not None and int(ranges[1].split("=")[1].rstrip("-")) > 0


def test_resume_of_a_part_file_left_by_a_killed_process(server, sample_dir, tmp_path):
    handler, url = server
    data = (sample_dir / "simplified" / "duck.ndjson").read_bytes()
    (tmp_path / "duck.ndjson.part").write_bytes(data[:1000])
    (tmp_path / "duck.ndjson.part.validator").write_text(f'"{hash(data)}"')  # as the killed process left it
    res = qd.download_category(url, "simplified", "duck", tmp_path / "duck.ndjson")
    assert res.resumed and (tmp_path / "duck.ndjson").read_bytes() == data
    assert handler.log[-1][1] == "bytes=1000-"
    assert not (tmp_path / "duck.ndjson.part.validator").exists()


def test_a_part_file_without_its_validator_is_fetched_again_whole(server, sample_dir, tmp_path):
    handler, url = server
    data = (sample_dir / "simplified" / "duck.ndjson").read_bytes()
    (tmp_path / "duck.ndjson.part").write_bytes(b"not a prefix of anything")
    res = qd.download_category(url, "simplified", "duck", tmp_path / "duck.ndjson")
    assert not res.resumed and (tmp_path / "duck.ndjson").read_bytes() == data
    assert handler.log[-1][1] is None


def test_a_file_changed_on_the_server_between_attempts_is_not_spliced(server, sample_dir, tmp_path):
    handler, url = server
    served = tmp_path / "served"
    (served / "raw").mkdir(parents=True)
    original = (sample_dir / "raw" / "apple.ndjson").read_bytes()
    (served / "raw" / "apple.ndjson").write_bytes(original)
    handler.root = served
    handler.plan["/full/raw/apple.ndjson"] = ["cut_then_change"]
    res = qd.download_category(url, "raw", "apple", tmp_path / "a.ndjson", backoff=0.01)
    assert (tmp_path / "a.ndjson").read_bytes() == original[::-1]  # the new file, whole
    assert res.attempts == 2 and not res.resumed
    ranges = [r for p, r in handler.log if p == "/full/raw/apple.ndjson"]
    assert ranges[1] is not None  # it did ask to resume; If-Range made the server send it all


def test_404_fails_at_once_without_retries(server, tmp_path):
    handler, url = server
    with pytest.raises(qd.SourceNotFoundError, match="404"):
        qd.download_category(url, "simplified", "zigzag", tmp_path / "z.ndjson", backoff=0.01)
    assert len(handler.log) == 1 and not (tmp_path / "z.ndjson").exists()


def test_500_then_success_is_retried_with_backoff(server, sample_dir, tmp_path):
    handler, url = server
    handler.plan["/full/simplified/The Eiffel Tower.ndjson"] = ["500", "500"]
    # the sample has no Eiffel Tower: serve the fixture folder for this test
    handler.root = Path(__file__).parents[1] / "data" / "quickdraw"
    t0 = time.monotonic()
    res = qd.download_category(url, "simplified", "The Eiffel Tower", tmp_path / "e.ndjson", backoff=0.05)
    assert res.attempts == 3 and time.monotonic() - t0 >= 0.05 + 0.1
    assert (tmp_path / "e.ndjson").read_bytes() == (handler.root / "simplified" / "The Eiffel Tower.ndjson").read_bytes()
    assert handler.log[0][0] == "/full/simplified/The Eiffel Tower.ndjson"  # URL-encoded on the wire


def test_timeout_is_retried(server, sample_dir, tmp_path):
    handler, url = server
    handler.plan["/full/simplified/face.ndjson"] = ["sleep"]
    res = qd.download_category(url, "simplified", "face", tmp_path / "f.ndjson", timeout=0.5, backoff=0.01)
    assert res.attempts == 2
    assert (tmp_path / "f.ndjson").read_bytes() == (sample_dir / "simplified" / "face.ndjson").read_bytes()


def test_persistent_500_gives_up_with_a_clear_error(server, tmp_path):
    handler, url = server
    handler.plan["/full/simplified/candle.ndjson"] = ["500"] * 10
    with pytest.raises(qd.DownloadError, match="gave up after 3 attempts.*HTTP 500"):
        qd.download_category(url, "simplified", "candle", tmp_path / "s.ndjson", retries=2, backoff=0.01)
    assert not (tmp_path / "s.ndjson").exists()


def test_local_folder_and_file_url_sources(sample_dir, tmp_path):
    for source in (str(sample_dir), sample_dir.as_uri(), str(sample_dir / "raw")):
        fmt = "raw"
        out = tmp_path / f"{abs(hash(source))}.ndjson"
        qd.download_category(source, fmt, "pig", out)
        assert out.read_bytes() == (sample_dir / "raw" / "pig.ndjson").read_bytes()
    with pytest.raises(qd.SourceNotFoundError):
        qd.download_category(str(sample_dir), "raw", "zigzag", tmp_path / "z.ndjson")


def test_a_relative_source_folder_is_read_from_the_working_directory(sample_dir, tmp_path, monkeypatch):
    monkeypatch.chdir(sample_dir.parent)
    result = qd.download_category(sample_dir.name, "raw", "pig", tmp_path / "pig.ndjson")
    assert result.url.startswith("file:///") and result.url.endswith(f"/{sample_dir.name}/raw/pig.ndjson")
    assert (tmp_path / "pig.ndjson").read_bytes() == (sample_dir / "raw" / "pig.ndjson").read_bytes()


def test_invalid_category_is_refused_before_any_request(server, tmp_path):
    handler, url = server
    with pytest.raises(qd.InvalidCategoryError):
        qd.download_category(url, "simplified", "../../etc/passwd", tmp_path / "x")
    assert handler.log == []
