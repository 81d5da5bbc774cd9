"""A cheap identity for a data file, for tagging tracked runs with their input."""

from __future__ import annotations

import hashlib
from pathlib import Path

__all__ = ["fingerprint"]

_MIB = 1 << 20
#: Files up to this size are hashed whole; larger ones by head, tail, size and mtime.
FULL_HASH_MAX_BYTES = 4 * _MIB


def fingerprint(path: str | Path) -> str:
    """A short string that changes when the file changes.

    Small files (up to 4 MiB) are identified by a SHA-256 of their whole
    content, so identical files on two machines agree. A database file is
    several GB: hashing it would take longer than loading the segments, so
    large files are identified by their size, modification time (ns) and a
    SHA-256 of their first and last MiB. An edit that keeps size, mtime, head
    and tail unchanged goes unnoticed; rewriting a file (a new mtime) is
    noticed even when its content is the same.

    Parameters
    ----------
    path : str or Path
        The file.

    Returns
    -------
    str
        ``"sha256:<16 hex>"`` for small files, ``"quick:<16 hex>"`` for large ones.

    Raises
    ------
    FileNotFoundError
        If ``path`` does not exist or is not a file.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"fingerprint: {path} is not a file")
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
