"""One-file persistence of the learned FNN state, written atomically.

Layout (all integers little-endian)::

    magic  b"WMMDFNN\\0"            8 bytes
    header length n               8 bytes, unsigned
    header                        n bytes, UTF-8 JSON: format version, caller's header,
                                  and the name, shape and byte length of every array
    arrays                        float64 little-endian, C order, in header order
    SHA-256 of everything above   32 bytes

A file is written to a temporary file in the same directory, fsync'd, renamed over the target
and the directory fsync'd, so a reader sees the old file or the new one, never a mix.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import struct
import tempfile
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from wmmd.fnn.network import Array

logger = logging.getLogger(__name__)

MAGIC = b"WMMDFNN\0"
FORMAT_VERSION = 1
_DIGEST = 32
_LEN = struct.Struct("<Q")


class FnnStateError(ValueError):
    """A state file cannot be loaded; nothing was changed."""


def encode(header: dict[str, Any], arrays: dict[str, Array]) -> bytes:
    """The bytes of a state file holding ``header`` and ``arrays`` (the layout above)."""
    blobs = [np.ascontiguousarray(a, dtype="<f8").tobytes() for a in arrays.values()]
    meta = [{"name": k, "shape": list(a.shape), "nbytes": len(b)}
            for (k, a), b in zip(arrays.items(), blobs, strict=True)]
    head = json.dumps({"format_version": FORMAT_VERSION, "header": header, "arrays": meta},
                      allow_nan=False).encode()
    body = b"".join([MAGIC, _LEN.pack(len(head)), head, *blobs])
    return body + hashlib.sha256(body).digest()


def write(path: Path, header: dict[str, Any], arrays: dict[str, Array]) -> None:
    """Write header and arrays to ``path`` atomically (temp file, fsync, rename)."""
    data = encode(header, arrays)
    path = path.resolve()
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    dir_fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)
    logger.info("FNN state written to %s (%d bytes)", path, len(data))


def read(path: Path) -> tuple[dict[str, Any], dict[str, Array]]:
    """Read and verify a state file; returns (caller's header, arrays).

    Raises FnnStateError for a missing, truncated, corrupt or foreign file or another version.
    """
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise FnnStateError(f"cannot read FNN state {path}: {exc}") from exc
    return decode(data, str(path))


def decode(data: bytes, path: str = "<bytes>") -> tuple[dict[str, Any], dict[str, Array]]:
    """The (caller's header, arrays) of a state file's bytes; ``path`` names them in errors
    (FnnStateError as :func:`read`)."""
    if len(data) < len(MAGIC) + _LEN.size + _DIGEST or not data.startswith(MAGIC):
        raise FnnStateError(f"{path} is not an FNN state file (bad magic or too short)")
    body, digest = data[:-_DIGEST], data[-_DIGEST:]
    if hashlib.sha256(body).digest() != digest:
        raise FnnStateError(f"{path} is truncated or corrupt (checksum mismatch)")
    (n,) = _LEN.unpack_from(body, len(MAGIC))
    start = len(MAGIC) + _LEN.size
    try:
        doc = json.loads(body[start:start + n].decode())
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise FnnStateError(f"{path}: unreadable header: {exc}") from exc
    if not isinstance(doc, dict) or doc.get("format_version") != FORMAT_VERSION:
        version = doc.get("format_version") if isinstance(doc, dict) else None
        raise FnnStateError(
            f"{path}: format version {version!r}, this build reads {FORMAT_VERSION}"
        )
    try:
        return dict(doc["header"]), _arrays(path, doc["arrays"], body, start + n)
    except FnnStateError:
        raise
    except (KeyError, TypeError, ValueError) as exc:
        raise FnnStateError(f"{path}: malformed header: {exc!r}") from exc


def _arrays(path: str, meta: list[dict[str, Any]], body: bytes, offset: int) -> dict[str, Array]:
    """Slice the array section of ``body`` as described by ``meta``."""
    out: dict[str, Array] = {}
    for item in meta:
        shape = tuple(int(s) for s in item["shape"])
        nbytes = int(item["nbytes"])
        if nbytes != 8 * int(np.prod(shape)) or offset + nbytes > len(body):
            raise FnnStateError(f"{path}: array {item['name']} does not fit its shape {shape}")
        out[item["name"]] = np.frombuffer(body, "<f8", nbytes // 8, offset).reshape(shape).copy()
        offset += nbytes
    if offset != len(body):
        raise FnnStateError(f"{path}: {len(body) - offset} unexpected trailing bytes")
    return out
