"""Files that are never half-written, and checkpoints that never execute code.

Writes go to a temporary file in the same directory, are flushed and fsynced, then renamed
over the target (atomic on POSIX), so a crash leaves either the old file or the new one.
"""

from __future__ import annotations

import json
import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import IO, Any

import torch

CHECKPOINT_FORMAT = "ehcama-checkpoint-1"


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def atomic_write(path: Path, write: Callable[[IO[bytes]], None]) -> None:
    """Call ``write`` on a binary handle of a temporary file, then rename it over ``path``."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        os.fchmod(fd, 0o666 & ~_umask())  # mkstemp makes 0600; give the file the usual mode
        with os.fdopen(fd, "wb") as handle:
            write(handle)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def atomic_write_bytes(path: Path, data: bytes) -> None:
    atomic_write(path, lambda h: h.write(data))


def atomic_write_text(path: Path, text: str) -> None:
    atomic_write_bytes(path, text.encode("utf-8"))


def atomic_write_json(path: Path, obj: Any) -> None:
    atomic_write_text(path, json.dumps(obj, indent=2, sort_keys=True) + "\n")


def save_checkpoint(path: Path, payload: dict[str, Any]) -> None:
    """``torch.save`` of plain containers and tensors, atomically."""
    atomic_write(path, lambda h: torch.save({"format": CHECKPOINT_FORMAT, **payload}, h))


def load_checkpoint(path: Path, map_location: str | torch.device = "cpu", mmap: bool = False) -> dict[str, Any]:
    """Load a checkpoint with ``weights_only=True``: tensors and plain containers only
    (``mmap``: its tensors stay in the file, read when used, as for the replay a caller drops).

    Raises:
        ValueError: one line naming the file, when it is missing, truncated, corrupt, carries
            pickled objects, or is not an ehcama checkpoint.
    """
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"checkpoint {path} does not exist")
    try:
        payload = torch.load(path, map_location=map_location, weights_only=True, mmap=mmap)
    except Exception as exc:  # torch raises UnpicklingError, RuntimeError, EOFError... on bad files
        text = " ".join(str(exc).split())
        detail = text.split("WeightsUnpickler error: ", 1)[-1].split(". ")[0] if text else type(exc).__name__
        if "Unsupported global" in text:
            raise ValueError(f"checkpoint {path} holds pickled objects, refused (state dicts only): {detail}") from None
        raise ValueError(f"checkpoint {path} is truncated or corrupt ({type(exc).__name__}: {detail[:160]})") from None
    if not isinstance(payload, dict) or payload.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"checkpoint {path} is not an {CHECKPOINT_FORMAT} file")
    return payload
