"""Content checksums (sha256) of files and folders: provenance, re-ingest detection, weights identity."""

from __future__ import annotations

import hashlib
import os
from pathlib import Path


def file_sha256(path: str | os.PathLike) -> str:
    """sha256 of a file's bytes (streamed; about 1 GB/s here)."""
    with open(path, "rb") as f:
        return hashlib.file_digest(f, "sha256").hexdigest()


def tree_sha256(path: str | os.PathLike, skip_hidden: bool = False) -> str:
    """sha256 of a file, or of a folder: every file's relative name and bytes, in name order.

    OSError propagates; callers turn it into their own error naming the file.
    """
    root = Path(path)
    if root.is_file():
        return file_sha256(root)
    h = hashlib.sha256()
    files = sorted(f for f in root.rglob("*") if f.is_file())
    for f in files:
        rel = f.relative_to(root)
        if skip_hidden and any(part.startswith(".") for part in rel.parts):
            continue
        h.update(str(rel).encode() + b"\0")
        with open(f, "rb") as fh:
            for block in iter(lambda fh=fh: fh.read(1 << 20), b""):
                h.update(block)
    return h.hexdigest()


def weights_sha256(path: str | os.PathLike) -> str:
    """sha256 of model weights: a file's bytes, or a folder's files (names and contents).

    The digest annotators record as provenance ``weights_sha256``, kept exactly as datasets
    already hold it: a folder's files whose names do not start with "." (hidden folders are
    walked), in the string order of their joined paths, each hashed as its path relative to the
    folder (no separator) followed by its bytes. It is not tree_sha256 (NUL separators, order by
    path parts); a file gives the same digest as file_sha256.
    """
    root = os.fspath(path)
    if os.path.isfile(root):
        return file_sha256(root)
    h = hashlib.sha256()
    files = sorted(os.path.join(d, f) for d, _, fs in os.walk(root) for f in fs if not f.startswith("."))
    for f in files:
        h.update(os.path.relpath(f, root).encode())
        with open(f, "rb") as fh:
            for block in iter(lambda fh=fh: fh.read(1 << 20), b""):
                h.update(block)
    return h.hexdigest()
