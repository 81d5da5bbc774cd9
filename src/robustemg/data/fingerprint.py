"""A cheap identity for a data file or folder, for tagging tracked runs with their input."""

from __future__ import annotations

import hashlib
from pathlib import Path

__all__ = ["fingerprint"]

_MIB = 1 << 20
#: Files up to this size are hashed whole; larger ones by head, tail, size and mtime.
FULL_HASH_MAX_BYTES = 4 * _MIB


def fingerprint(path: str | Path) -> str:
    """A short string that changes when the file (or a file of the folder) changes.

    Small files (up to 4 MiB) are identified by a SHA-256 of their whole
    content, so identical files on two machines agree. A database file is
    several GB: hashing it would take longer than loading the segments, so
    large files are identified by their size, modification time (ns) and a
    SHA-256 of their first and last MiB. An edit that keeps size, mtime, head
    and tail unchanged goes unnoticed; rewriting a file (a new mtime) is
    noticed even when its content is the same.

    A folder (a dataset stored as one file per trial, such as FlexEMG's) is identified
    by the relative paths and fingerprints of every file under it (hidden files and
    unfinished ``.part`` downloads left out), so it agrees across machines too.

    Parameters
    ----------
    path : str or Path
        The file or folder.

    Returns
    -------
    str
        ``"sha256:<16 hex>"`` for small files, ``"quick:<16 hex>"`` for large ones,
        ``"tree:<16 hex>"`` for a folder.

    Raises
    ------
    FileNotFoundError
        If ``path`` does not exist, or is a folder without files.
    """
    path = Path(path)
    if path.is_dir():
        return _folder_fingerprint(path)
    if not path.is_file():
        raise FileNotFoundError(f"fingerprint: {path} is not a file or folder")
    stat = path.stat()
    digest = hashlib.sha256()
    with path.open("rb") as fh:
        if stat.st_size <= FULL_HASH_MAX_BYTES:
            digest.update(fh.read())
            return f"sha256:{digest.hexdigest()[:16]}"
        digest.update(f"{stat.st_size}:{stat.st_mtime_ns}:".encode())
        digest.update(fh.read(_MIB))
        fh.seek(-_MIB, 2)
        digest.update(fh.read(_MIB))
    return f"quick:{digest.hexdigest()[:16]}"


def _folder_fingerprint(folder: Path) -> str:
    files = sorted(
        p for p in folder.rglob("*")
        if p.is_file() and p.suffix != ".part"
        and not any(part.startswith(".") for part in p.relative_to(folder).parts)
    )
    if not files:
        raise FileNotFoundError(f"fingerprint: folder {folder} holds no files")
    digest = hashlib.sha256()
    for file in files:
        digest.update(f"{file.relative_to(folder).as_posix()}\0{fingerprint(file)}\n".encode())
    return f"tree:{digest.hexdigest()[:16]}"
