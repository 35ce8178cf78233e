"""Files that are whole or absent: atomic writes, checksums, safe model files, versions.

Every file Pinpoint writes appears atomically: it is written to a temporary name and
renamed, so a reader (or a run killed at any moment) sees the old file or the new one,
never half of one. Model files hold plain tensors and numbers only and are read with
``torch.load(weights_only=True)``, which refuses to run code from the file.
"""

from __future__ import annotations

import hashlib
import json
import os
import platform
from pathlib import Path

import numpy as np

from landers.errors import InputError


def write_json_atomic(path: Path, data, default=None) -> None:
    """Writes JSON to a temporary name, then renames it. ``default`` as in json.dumps
    (numpy scalars and arrays are converted when it is None)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data, indent=2, sort_keys=True, default=default or json_default))
    os.replace(tmp, path)


def json_default(o):
    """json.dumps ``default`` for numpy scalars and arrays."""
    if isinstance(o, (np.floating, np.integer, np.bool_)):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"{type(o).__name__} is not JSON serialisable")


def read_json(path: Path, default=None):
    """The JSON in ``path``, ``default`` when the file does not exist, and an InputError
    naming the file when it exists but is not valid JSON."""
    path = Path(path)
    if not path.exists():
        return default
    try:
        return json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise InputError(f"{path} is damaged (not valid JSON: {err}); delete it to rebuild it") from None


def atomic_torch_save(payload: dict, path: Path) -> None:
    """torch.save to a temporary name, then rename."""
    import torch

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    torch.save(payload, tmp)
    os.replace(tmp, path)


def safe_torch_load(path: "Path | bytes", expected_format: str | None = None) -> dict:
    """A model or checkpoint dict, read without executing code from the file (a path, or
    the file's bytes).

    Raises InputError (one line) for a missing, damaged, unsafe or foreign file."""
    import torch

    if isinstance(path, (bytes, bytearray)):  # a file's content, e.g. sent to a cluster worker
        import io

        source, path = io.BytesIO(path), Path("<model bytes>")
    else:
        path = Path(path)
        if not path.exists():
            raise InputError(f"no model file at {path}")
        source = path
    try:
        payload = torch.load(source, map_location="cpu", weights_only=True)
    except Exception as err:  # UnpicklingError for code in the file, RuntimeError for a truncated zip
        raise InputError(f"{path} is damaged or not a safe Pinpoint model file ({type(err).__name__}); "
                         "refusing to load it") from None
    if not isinstance(payload, dict) or (expected_format is not None and payload.get("format") != expected_format):
        raise InputError(f"{path} is not a {expected_format or 'Pinpoint'} file")
    return payload


def array_checksum(arrays: dict) -> str:
    """SHA-256 over the names, dtypes, shapes and bytes of ``arrays``, in name order."""
    h = hashlib.sha256()
    for name in sorted(arrays):
        a = np.ascontiguousarray(arrays[name])
        h.update(name.encode())
        h.update(str(a.dtype).encode())
        h.update(repr(a.shape).encode())
        h.update(a.tobytes())
    return h.hexdigest()


def software_versions() -> dict:
    """Python, numpy, drake and torch versions (recorded in manifests and run settings)."""
    from importlib.metadata import PackageNotFoundError, version

    versions = {"python": platform.python_version(), "numpy": np.__version__}
    for package in ("drake", "torch"):
        try:
            versions[package] = version(package)
        except PackageNotFoundError:  # pragma: no cover - built from source
            versions[package] = "unknown"
    return versions


LOCK_NAME = ".pinpoint.lock"


class FolderLock:
    """An exclusive, advisory lock on a folder, held while a command writes into it.

    The lock is ``fcntl.flock`` on ``FOLDER/.pinpoint.lock``; the kernel releases it when
    the holding process exits, however it exits, so a dead process never keeps it. The
    file records who holds it, for the message the second process prints."""

    def __init__(self, folder: Path, command: str):
        self.folder = Path(folder)
        self.command = command
        self._file = None

    def __enter__(self) -> "FolderLock":
        import datetime
        import fcntl
        import socket

        self.folder.mkdir(parents=True, exist_ok=True)
        path = self.folder / LOCK_NAME
        f = open(path, "a+")
        try:
            fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            f.seek(0)
            holder = f.read().strip() or "another process"
            f.close()
            raise InputError(f"{self.folder} is in use by {holder}; wait for it to finish or stop it, "
                             "then rerun") from None
        f.seek(0)
        f.truncate()
        f.write(f"'{self.command}' (pid {os.getpid()} on {socket.gethostname()}, since "
                f"{datetime.datetime.now().isoformat(timespec='seconds')})")
        f.flush()
        self._file = f
        return self

    def __exit__(self, *exc) -> None:
        import fcntl

        if self._file is not None:
            self._file.seek(0)
            self._file.truncate()
            fcntl.flock(self._file.fileno(), fcntl.LOCK_UN)
            self._file.close()
            self._file = None
