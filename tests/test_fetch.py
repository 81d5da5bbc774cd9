"""``data fetch flexemg`` against a local copy served on 127.0.0.1 (no other network)."""

from __future__ import annotations

import hashlib
import http.server
import shutil
import threading
from pathlib import Path

import pytest

from flexemg_helpers import real_flexemg_folder
from robustemg import cli
from robustemg.data.fetch import (
    FLEXEMG_COMMIT,
    fetch_flexemg,
    flexemg_folder,
    read_manifest,
    select_subjects,
)

FILES = ("arraymap.mat", "data/001-Session1Train/001-001.mat", "data/001-Session2Test/001-003.mat")


class _Handler(http.server.SimpleHTTPRequestHandler):
    """Serves the server's folder; optionally honours ``Range`` or cuts files short."""

    def log_message(self, *args):  # keep the test output quiet
        pass

    def do_GET(self):  # noqa: N802 - http.server's name
        server = self.server
        server.requests.append((self.path, self.headers.get("Range")))
        path = Path(self.translate_path(self.path))
        if not path.is_file():
            self.send_error(404)
            return
        body = path.read_bytes()
        start = 0
        rng = self.headers.get("Range")
        if rng and server.ranges:
            start = int(rng.removeprefix("bytes=").rstrip("-"))
            if start >= len(body):
                self.send_error(416)
                return
            self.send_response(206)
            self.send_header("Content-Range", f"bytes {start}-{len(body) - 1}/{len(body)}")
        else:
            self.send_response(200)
        self.send_header("Content-Length", str(len(body) - start))
        self.end_headers()
        payload = body[start:]
        if server.cut is not None and self.path.endswith(server.cut):
            payload = payload[: len(payload) // 2]  # the connection drops halfway
            server.cut = None
        self.wfile.write(payload)
        server.sent += len(payload)


@pytest.fixture
def upstream(tmp_path):
    """A tmp copy of a few real files, its own manifest, and a server on 127.0.0.1."""
    real = real_flexemg_folder()
    served = tmp_path / "served"
    for rel in FILES:
        (served / rel).parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(real / rel, served / rel)
    manifest = {rel: hashlib.sha256((served / rel).read_bytes()).hexdigest() for rel in FILES}
    server = http.server.ThreadingHTTPServer(
        ("127.0.0.1", 0), lambda *a: _Handler(*a, directory=str(served))
    )
    server.requests, server.ranges, server.cut, server.sent = [], False, None, 0
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    url = f"http://127.0.0.1:{server.server_address[1]}/"
    yield served, manifest, server, url
    server.shutdown()
    server.server_close()


pytestmark = pytest.mark.slow  # real files and a server thread


def test_fetch_checks_everything_and_a_second_call_does_nothing(upstream, tmp_path, capsys):
    served, manifest, server, url = upstream
    dest = tmp_path / "dest"
    report = fetch_flexemg(dest, base_url=url, manifest=manifest, progress=False)
    assert report.ok and sorted(report.downloaded) == sorted(FILES) and not report.present
    for rel in FILES:
        assert (dest / rel).read_bytes() == (served / rel).read_bytes()
        assert not (dest / f"{rel}.part").exists()
    server.requests.clear()
    (tmp_path / "m.sha256").write_text("".join(f"{d}  {r}\n" for r, d in manifest.items()))
    status = cli.main(["data", "fetch", "flexemg", "--dest", str(dest), "--base-url", url,
                       "--manifest", str(tmp_path / "m.sha256")])
    assert status == 0 and server.requests == []
    assert "nothing to do" in capsys.readouterr().out


def test_a_corrupted_file_is_reported_by_name_and_not_accepted(upstream, tmp_path, capsys):
    served, manifest, server, url = upstream
    bad = FILES[1]
    data = bytearray((served / bad).read_bytes())
    data[1000] ^= 0xFF  # one byte changed
    (served / bad).write_bytes(bytes(data))
    (tmp_path / "m.sha256").write_text("".join(f"{d}  {r}\n" for r, d in manifest.items()))
    dest = tmp_path / "dest"
    status = cli.main(["data", "fetch", "flexemg", "--dest", str(dest), "--base-url", url,
                       "--manifest", str(tmp_path / "m.sha256")])
    out = capsys.readouterr().out
    assert status == 1
    assert f"FAILED {bad}: checksum mismatch" in out
    assert not (dest / bad).exists() and not (dest / f"{bad}.part").exists()
    assert (dest / FILES[0]).is_file() and (dest / FILES[2]).is_file()  # the others are in place


def test_a_corrupted_file_in_place_is_set_aside_and_fetched_again(upstream, tmp_path):
    served, manifest, server, url = upstream
    dest = tmp_path / "dest"
    assert fetch_flexemg(dest, base_url=url, manifest=manifest, progress=False).ok
    data = bytearray((dest / FILES[2]).read_bytes())
    data[-1] ^= 0x01
    (dest / FILES[2]).write_bytes(bytes(data))
    report = fetch_flexemg(dest, base_url=url, manifest=manifest, progress=False)
    assert report.ok and report.set_aside == [FILES[2]] and report.downloaded == [FILES[2]]
    assert (dest / FILES[2]).read_bytes() == (served / FILES[2]).read_bytes()
    assert (dest / f"{FILES[2]}.corrupt").read_bytes() == bytes(data)


def test_an_interrupted_download_resumes_with_a_range_request(upstream, tmp_path):
    served, manifest, server, url = upstream
    server.ranges, server.cut = True, FILES[1]
    dest = tmp_path / "dest"
    first = fetch_flexemg(dest, base_url=url, manifest=manifest, progress=False)
    assert not first.ok and list(first.failed) == [FILES[1]] and "resume" in first.failed[FILES[1]]
    size = (served / FILES[1]).stat().st_size
    part = dest / f"{FILES[1]}.part"
    kept = part.stat().st_size  # what arrived before the drop (the server sent half)
    assert 0 < kept <= size // 2
    server.requests.clear()
    server.sent = 0
    second = fetch_flexemg(dest, base_url=url, manifest=manifest, progress=False)
    assert second.ok and second.resumed == [FILES[1]]
    assert server.requests == [(f"/{FILES[1]}", f"bytes={kept}-")]
    assert server.sent == size - kept  # only the missing part came again
    assert (dest / FILES[1]).read_bytes() == (served / FILES[1]).read_bytes()


def test_a_partial_download_restarts_where_ranges_are_ignored_or_the_part_is_stale(upstream, tmp_path):
    served, manifest, server, url = upstream
    dest = tmp_path / "dest"
    part = dest / f"{FILES[1]}.part"
    part.parent.mkdir(parents=True)
    part.write_bytes(b"stale bytes of some other download")
    # No Range support: the server answers 200 and the part is rewritten from its first byte.
    assert fetch_flexemg(dest, base_url=url, manifest=manifest, progress=False).ok
    assert (dest / FILES[1]).read_bytes() == (served / FILES[1]).read_bytes()
    # Range support, but the part's bytes are wrong: the resumed file fails, then a fresh one passes.
    (dest / FILES[1]).unlink()
    part.write_bytes(b"x" * 100)
    server.ranges = True
    report = fetch_flexemg(dest, base_url=url, manifest=manifest, progress=False)
    assert report.ok and report.resumed == [] and report.downloaded == [FILES[1]]
    assert (dest / FILES[1]).read_bytes() == (served / FILES[1]).read_bytes()


def test_the_package_manifest_is_upstreams(tmp_path, monkeypatch):
    manifest = read_manifest()
    assert len(manifest) == 151 and "arraymap.mat" in manifest
    assert len(select_subjects(manifest, [1])) == 51
    real = real_flexemg_folder()
    assert read_manifest(real / "MANIFEST.sha256") == manifest
    assert FLEXEMG_COMMIT == "8ce40c5341f7099ea4e6d5db220752cdfaf9c74a"
    monkeypatch.setenv("ROBUSTEMG_FLEXEMG", str(tmp_path))
    assert flexemg_folder(None) == tmp_path and flexemg_folder("/x/y") == Path("/x/y")
    monkeypatch.delenv("ROBUSTEMG_FLEXEMG")
    assert flexemg_folder(None).parts[-2:] == ("data", "flexemg")
