"""MAT-file formats: tell v5 from v7.3 (HDF5) by content, and write the v7.3 header.

MATLAB v7.3 files are HDF5 files with a 512-byte user block whose first 128
bytes are a MAT header ("MATLAB 7.3 MAT-file ..."); the HDF5 superblock follows
at byte 512. MATLAB v5 files start with a 128-byte header: 116 bytes of text
beginning "MATLAB 5.0 MAT-file", 8 bytes of subsystem offset, a 2-byte version
and the 2-byte endian indicator "IM" (little endian) or "MI" (big endian).
The extension says nothing: files are recognised from these bytes.
"""

from __future__ import annotations

import datetime as _dt
from pathlib import Path
from typing import Literal

__all__ = [
    "HDF5_SIGNATURE",
    "MAT_HEADER_BYTES",
    "USERBLOCK_BYTES",
    "mat_format",
    "write_mat73_header",
]

#: The 8-byte signature that starts an HDF5 superblock.
HDF5_SIGNATURE = b"\x89HDF\r\n\x1a\n"
#: Size of the MAT header at the start of v5 and v7.3 files.
MAT_HEADER_BYTES = 128
#: MATLAB's v7.3 user block: the HDF5 superblock starts after it.
USERBLOCK_BYTES = 512
# HDF5 looks for its superblock at 0, 512, 1024, 2048, ... (user blocks are
# powers of two from 512); a few offsets cover every user block MATLAB writes.
_SUPERBLOCK_OFFSETS = (0, 512, 1024, 2048, 4096, 8192)


def _describe(head: bytes) -> str:
    text = head[:40].decode("ascii", errors="replace").strip()
    return repr(text) if text else "an empty file"


def mat_format(path: str | Path) -> Literal["hdf5", "v5"]:
    """Format of a MAT file, read from its first bytes.

    Parameters
    ----------
    path : str or Path
        The file.

    Returns
    -------
    {"hdf5", "v5"}
        ``"hdf5"`` for MATLAB v7.3 (or any HDF5 file), ``"v5"`` for v5/v6/v7
        MAT files (read with ``scipy.io.loadmat``).

    Raises
    ------
    FileNotFoundError
        If the file does not exist.
    ValueError
        If the bytes are neither a v5 MAT header nor an HDF5 signature, or a
        v7.3 header has no HDF5 data behind it (a truncated file).
    """
    path = Path(path)
    with path.open("rb") as fh:
        head = fh.read(MAT_HEADER_BYTES)
        for offset in _SUPERBLOCK_OFFSETS:
            fh.seek(offset)
            if fh.read(len(HDF5_SIGNATURE)) == HDF5_SIGNATURE:
                return "hdf5"
    if head.startswith(b"MATLAB 7.3"):
        raise ValueError(
            f"{path}: the header says MATLAB 7.3 but no HDF5 superblock follows at byte "
            f"{USERBLOCK_BYTES}; expected an HDF5 file (truncated or corrupt?)"
        )
    if (
        head.startswith(b"MATLAB")
        and len(head) == MAT_HEADER_BYTES
        and head[126:128] in (b"IM", b"MI")
    ):
        return "v5"
    raise ValueError(
        f"{path}: not a MAT file: expected a 'MATLAB 5.0 MAT-file' header or an HDF5 "
        f"(MATLAB 7.3) signature, found {_describe(head)}"
    )


def write_mat73_header(path: str | Path) -> None:
    """Write MATLAB's 128-byte v7.3 header into the user block of an HDF5 file.

    The file must have been created with ``h5py.File(path, "w",
    userblock_size=512)`` and closed; HDF5 leaves the user block untouched, so
    the header can be written afterwards. MATLAB checks this header to open the
    file as v7.3.

    Raises
    ------
    ValueError
        If the file has no 512-byte user block (its HDF5 superblock is not at
        byte 512).
    """
    path = Path(path)
    with path.open("r+b") as fh:
        fh.seek(USERBLOCK_BYTES)
        if fh.read(len(HDF5_SIGNATURE)) != HDF5_SIGNATURE:
            raise ValueError(
                f"{path}: expected an HDF5 file with a {USERBLOCK_BYTES}-byte user block "
                "(h5py.File(..., userblock_size=512))"
            )
        created = _dt.datetime.now(_dt.UTC).strftime("%a %b %d %H:%M:%S %Y")
        text = f"MATLAB 7.3 MAT-file, Platform: GLNXA64, Created on: {created} HDF5 schema 1.00 ."
        # 116 bytes of text, 8 bytes of subsystem data offset (unused), version
        # 0x0200 and the endian indicator, exactly as MATLAB writes them.
        header = text.encode("ascii").ljust(116, b" ") + b"\x00" * 8 + b"\x00\x02" + b"IM"
        fh.seek(0)
        fh.write(header)
