"""Download the FlexEMG recordings at their pinned upstream commit and check every file.

``python -m robustemg data fetch flexemg [--dest DIR]`` calls :func:`fetch_flexemg`:
each file of the manifest (the SHA-256 of every data file of upstream commit
:data:`FLEXEMG_COMMIT`, committed with the package as ``flexemg_manifest.sha256``)
that is not already in place with its checksum is downloaded from
``<base_url><path>`` (by default GitHub's raw files at the pinned commit; the base URL
is a setting, ``--base-url`` or ``$ROBUSTEMG_FLEXEMG_URL``, so a mirror or a test's
local server can stand in) into ``<path>.part``, checked, and only then renamed into
place. So:

- a file whose checksum does not match is reported by name and never put in place
  (a corrupt file already in place is set aside as ``<name>.corrupt``);
- an interrupted download leaves its ``.part``; the next call resumes it with an
  HTTP ``Range`` request where the server honours one and restarts it where it does
  not (or where the resumed file fails its checksum);
- a second call with every file in place and intact downloads nothing.

The data are GPL-3.0 and never part of this repository; only their checksums are.
Where a run finds the folder: :func:`flexemg_folder`.
"""

from __future__ import annotations

import hashlib
import http.client
import os
import re
import urllib.error
import urllib.request
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

from filelock import FileLock

from ..core.paths import repo_root

__all__ = [
    "BASE_URL_ENV",
    "FLEXEMG_COMMIT",
    "FLEXEMG_REPOSITORY",
    "FOLDER_ENV",
    "FetchReport",
    "check_folder",
    "default_base_url",
    "default_folder",
    "fetch_flexemg",
    "flexemg_folder",
    "read_manifest",
    "select_subjects",
    "sha256_file",
]

FLEXEMG_REPOSITORY = "a-moin/flexemg"
FLEXEMG_COMMIT = "8ce40c5341f7099ea4e6d5db220752cdfaf9c74a"
#: Environment variable naming the FlexEMG folder (after ``data.folder``).
FOLDER_ENV = "ROBUSTEMG_FLEXEMG"
#: Environment variable replacing the download's base URL.
BASE_URL_ENV = "ROBUSTEMG_FLEXEMG_URL"
_MANIFEST_RESOURCE = "flexemg_manifest.sha256"
_LINE = re.compile(r"^([0-9a-f]{64}) [ *]?(\S.*)$")
_CHUNK = 1 << 16


def default_base_url() -> str:
    """``$ROBUSTEMG_FLEXEMG_URL``, else GitHub's raw files of the pinned commit (ends with ``/``)."""
    url = os.environ.get(BASE_URL_ENV) or (
        f"https://raw.githubusercontent.com/{FLEXEMG_REPOSITORY}/{FLEXEMG_COMMIT}/"
    )
    return url if url.endswith("/") else url + "/"


def default_folder() -> Path:
    """The fetch command's default destination: ``<repo>/data/flexemg`` (git-ignored)."""
    return repo_root() / "data" / "flexemg"


def flexemg_folder(folder: str | os.PathLike | None = None) -> Path:
    """Where the FlexEMG files are: ``folder`` (a grid file's ``data.folder``), else
    ``$ROBUSTEMG_FLEXEMG``, else :func:`default_folder`; relative paths from the repository."""
    chosen = Path(folder or os.environ.get(FOLDER_ENV) or default_folder()).expanduser()
    return chosen if chosen.is_absolute() else repo_root() / chosen


def read_manifest(path: str | os.PathLike | None = None) -> dict[str, str]:
    """The manifest ``sha256  relative/path`` lines as ``{path: sha256}``.

    Parameters
    ----------
    path : path-like, optional
        A manifest file (``sha256sum`` format); default the package's own.

    Raises
    ------
    ValueError
        For a line that is not ``<64 hex digits>  <path>``, an absolute path or one
        with ``..`` (a manifest never writes outside the destination), or a path twice.
    """
    if path is None:
        text = resources.files("robustemg.data").joinpath(_MANIFEST_RESOURCE).read_text()
        where = f"robustemg/data/{_MANIFEST_RESOURCE}"
    else:
        text, where = Path(path).read_text(), str(path)
    out: dict[str, str] = {}
    for number, line in enumerate(text.splitlines(), 1):
        if not line.strip():
            continue
        match = _LINE.match(line.strip())
        if match is None:
            raise ValueError(f"{where}:{number}: expected '<sha256>  <path>', got {line!r}")
        digest, rel = match.groups()
        parts = Path(rel).parts
        if Path(rel).is_absolute() or ".." in parts:
            raise ValueError(f"{where}:{number}: path {rel!r} must be relative, without '..'")
        if rel in out:
            raise ValueError(f"{where}:{number}: {rel} is listed twice")
        out[rel] = digest
    if not out:
        raise ValueError(f"{where}: no files listed")
    return out


def select_subjects(manifest: Mapping[str, str], subjects: Iterable[int] | None) -> dict[str, str]:
    """The manifest's files of ``subjects`` (``data/SSS-*``) plus every file outside ``data/``."""
    if subjects is None:
        return dict(manifest)
    prefixes = tuple(f"data/{int(s):03d}-" for s in subjects)
    out = {p: d for p, d in manifest.items() if not p.startswith("data/") or p.startswith(prefixes)}
    if not any(p.startswith(prefixes) for p in out):
        raise ValueError(f"subjects {list(subjects)}: the manifest lists no file of them")
    return out


def sha256_file(path: str | os.PathLike) -> str:
    """Hex SHA-256 of a file, read a chunk at a time."""
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()


@dataclass
class FetchReport:
    """What :func:`fetch_flexemg` found and did.

    Attributes
    ----------
    folder : Path
    present : list of str
        Files already in place with their checksum (nothing downloaded).
    downloaded : list of str
        Files downloaded (or resumed), checked and put in place.
    resumed : list of str
        Of ``downloaded``, those continued from a ``.part`` with a ``Range`` request.
    set_aside : list of str
        Files in place whose checksum did not match, renamed ``<name>.corrupt``.
    failed : dict of str -> str
        Files not in place after the call, and why (checksum mismatch, HTTP error).
    """

    folder: Path
    present: list[str] = field(default_factory=list)
    downloaded: list[str] = field(default_factory=list)
    resumed: list[str] = field(default_factory=list)
    set_aside: list[str] = field(default_factory=list)
    failed: dict[str, str] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        """Every file of the selection is in place with its checksum."""
        return not self.failed

    def lines(self) -> list[str]:
        """The report, one line per fact, failures by name."""
        total = len(self.present) + len(self.downloaded) + len(self.failed)
        out = [f"FlexEMG in {self.folder}: {total} files checked against the manifest "
               f"(upstream {FLEXEMG_REPOSITORY} at {FLEXEMG_COMMIT[:12]})"]
        if self.present and not self.downloaded and not self.failed:
            out.append(f"  all {len(self.present)} already in place and intact: nothing to do")
        else:
            out.append(f"  already in place: {len(self.present)}; downloaded: {len(self.downloaded)}"
                       + (f" ({len(self.resumed)} resumed)" if self.resumed else ""))
        out += [f"  set aside (checksum mismatch in place): {p} -> {p}.corrupt" for p in self.set_aside]
        out += [f"  FAILED {p}: {why}" for p, why in sorted(self.failed.items())]
        return out


def check_folder(
    folder: str | os.PathLike, manifest: Mapping[str, str]
) -> tuple[list[str], list[str], list[str]]:
    """Compare a folder with a manifest: ``(intact, missing, mismatched)`` relative paths."""
    folder = Path(folder)
    intact, missing, mismatched = [], [], []
    for rel, digest in manifest.items():
        path = folder / rel
        if not path.is_file():
            missing.append(rel)
        elif sha256_file(path) != digest:
            mismatched.append(rel)
        else:
            intact.append(rel)
    return intact, missing, mismatched


def _download(url: str, part: Path, timeout: float) -> bool:
    """Download ``url`` into ``part``, continuing an existing ``part``; True if it resumed.

    A non-empty ``part`` is continued with ``Range: bytes=<size>-``; a server that
    answers 200 (it ignores ranges) or 416 (the part is already as long as the file,
    or longer) has the part restarted from its first byte.
    """
    offset = part.stat().st_size if part.is_file() else 0
    request = urllib.request.Request(url)
    if offset:
        request.add_header("Range", f"bytes={offset}-")
    try:
        response = urllib.request.urlopen(request, timeout=timeout)
    except urllib.error.HTTPError as err:
        if err.code == 416 and offset:
            part.unlink()
            return _download(url, part, timeout)
        raise
    with response:
        resumed = (
            offset > 0
            and response.status == 206
            and (response.headers.get("Content-Range") or "").startswith(f"bytes {offset}-")
        )
        expected = response.headers.get("Content-Length")
        written = 0
        with open(part, "ab" if resumed else "wb") as fh:
            for chunk in iter(lambda: response.read(_CHUNK), b""):
                fh.write(chunk)
                written += len(chunk)
    # http.client returns a short body at a dropped connection without an error.
    if expected is not None and written < int(expected):
        raise OSError(f"connection closed after {written} of {expected} bytes")
    return resumed


def _fetch_one(rel: str, digest: str, folder: Path, base_url: str, timeout: float,
               report: FetchReport) -> None:
    target = folder / rel
    target.parent.mkdir(parents=True, exist_ok=True)
    part = target.with_name(target.name + ".part")
    url = base_url + rel
    why = ""
    for _ in range(2):
        try:
            resumed = _download(url, part, timeout)
        except (urllib.error.URLError, http.client.HTTPException, OSError, ValueError) as err:
            # The part stays: the next call resumes it.
            why = f"download from {url} failed ({err}); run the command again to resume"
            break
        got = sha256_file(part)
        if got == digest:
            os.replace(part, target)
            report.downloaded.append(rel)
            if resumed:
                report.resumed.append(rel)
            return
        part.unlink()
        why = f"checksum mismatch: got sha256 {got}, the manifest says {digest}; not accepted"
        if not resumed:
            break  # a whole fresh download that mismatches: the source's file is not the manifest's
        # A resumed file that mismatches: its first part may be stale; once more from scratch.
    report.failed[rel] = why


def fetch_flexemg(
    dest: str | os.PathLike | None = None,
    *,
    subjects: Iterable[int] | None = None,
    base_url: str | None = None,
    manifest: Mapping[str, str] | str | os.PathLike | None = None,
    timeout: float = 60.0,
    progress: bool = True,
) -> FetchReport:
    """Download what is missing or damaged of the FlexEMG files and check every file.

    Parameters
    ----------
    dest : path-like, optional
        The destination (default :func:`flexemg_folder`: ``$ROBUSTEMG_FLEXEMG``, else
        ``<repo>/data/flexemg``); the upstream layout is kept (``arraymap.mat``, ``data/...``).
    subjects : iterable of int, optional
        Only these subjects' trials (and ``arraymap.mat``); default all three.
    base_url : str, optional
        Where ``<path>`` is downloaded from: ``<base_url><path>``; default
        :func:`default_base_url`.
    manifest : mapping or path-like, optional
        ``{path: sha256}`` or a manifest file; default the package's.
    timeout : float
        Seconds before a stalled connection fails.
    progress : bool
        A progress bar over the files to download.

    Returns
    -------
    FetchReport
        ``ok`` is False when some file is not in place with its checksum.
    """
    from tqdm.auto import tqdm

    if manifest is None or isinstance(manifest, str | os.PathLike):
        manifest = read_manifest(manifest)
    wanted = select_subjects(manifest, subjects)
    folder = flexemg_folder(dest)
    folder.mkdir(parents=True, exist_ok=True)
    base = base_url or default_base_url()
    base = base if base.endswith("/") else base + "/"
    report = FetchReport(folder=folder)
    # One fetch at a time per folder: two would write the same .part files.
    with FileLock(str(folder / ".fetch.lock")):
        intact, missing, mismatched = check_folder(folder, wanted)
        report.present = intact
        for rel in mismatched:
            # Never read as data again: set aside under another name, then downloaded afresh.
            os.replace(folder / rel, folder / f"{rel}.corrupt")
            report.set_aside.append(rel)
        todo = sorted(missing + mismatched)
        for rel in tqdm(todo, desc="FlexEMG", unit="file", disable=not progress or not todo):
            _fetch_one(rel, wanted[rel], folder, base, timeout, report)
    return report
