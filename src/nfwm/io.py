"""Files that a killed process cannot leave half written, and locks between processes.

Every file nfwm writes that a later run reads (checkpoints, dataset caches,
metrics, reports, macros) goes through `atomic_write`: the bytes go to a
temporary file in the same directory, are fsynced, and the temporary file is
renamed over the target. A reader sees the old file or the new one, never a
prefix. A write that fails (a full disk) removes its temporary file and leaves
the old target untouched.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import hashlib
import io
import json
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path


class NfwmError(Exception):
    """An error a user can fix; the command line prints its message on one line and exits 2."""


def atomic_write(path: str | os.PathLike, data: bytes) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        # mkstemp creates mode 0600; results are shared files, so honour the umask instead.
        os.fchmod(fd, 0o666 & ~_umask())
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException as exc:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        if isinstance(exc, OSError) and exc.errno in (errno.ENOSPC, errno.EDQUOT):
            raise NfwmError(
                f"no space left to write {path}: free some disk space and rerun (the previous file is intact)"
            ) from exc
        raise
    # Make the rename itself durable.
    with contextlib.suppress(OSError):
        dir_fd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(dir_fd)
        finally:
            os.close(dir_fd)


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    atomic_write(path, text.encode("utf-8"))


def atomic_write_json(path: str | os.PathLike, obj) -> None:
    atomic_write_text(path, json.dumps(obj, indent=2, sort_keys=True, allow_nan=True) + "\n")


def atomic_torch_save(obj, path: str | os.PathLike) -> None:
    import torch

    buf = io.BytesIO()
    torch.save(obj, buf)
    atomic_write(path, buf.getvalue())


def atomic_savez(path: str | os.PathLike, **arrays) -> None:
    import numpy as np

    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    atomic_write(path, buf.getvalue())


def sha256_bytes(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def append_jsonl(path: str | os.PathLike, record: dict) -> None:
    """Append one JSON line. A torn last line (a kill mid-write) is skipped by `read_jsonl`."""
    try:
        with open(path, "a", encoding="utf-8") as f:
            f.write(json.dumps(record, allow_nan=True) + "\n")
            f.flush()
    except OSError as exc:
        if exc.errno in (errno.ENOSPC, errno.EDQUOT):
            raise NfwmError(
                f"no space left to write {path} (a log line): free some disk space and rerun "
                "(the last checkpoint is intact)"
            ) from exc
        raise


def read_jsonl(path: str | os.PathLike) -> list[dict]:
    out = []
    if not os.path.exists(path):
        return out
    with open(path, encoding="utf-8") as f:
        for line in f:
            if not line.endswith("\n"):
                break  # torn final line of a killed writer
            with contextlib.suppress(json.JSONDecodeError):
                out.append(json.loads(line))
    return out


@contextlib.contextmanager
def file_lock(path: str | os.PathLike, blocking: bool = False) -> Iterator[bool]:
    """An exclusive advisory lock (fcntl.flock) held for the block; yields whether it was taken.

    The kernel drops the lock when the holder dies, so a killed run never leaves a stale lock.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | (0 if blocking else fcntl.LOCK_NB))
            taken = True
        except BlockingIOError:
            taken = False
        yield taken
    finally:
        os.close(fd)


def atomic_write_jsonl(path: str | os.PathLike, records: list[dict]) -> None:
    """Replace a JSON-lines file at once (in the format `append_jsonl` writes)."""
    atomic_write_text(path, "".join(json.dumps(r, allow_nan=True) + "\n" for r in records))
