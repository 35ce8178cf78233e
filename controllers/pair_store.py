"""The consolidated pairs store of a campaign folder: DIR/pairs/, one set of ``.npy``
files per split, memory-mappable, so that a training start reads three arrays instead of
every trajectory file.

Layout (format ``pinpoint-pairs-v1``):

- ``pairs/<split>.states.npy`` [P, n_x], ``<split>.controls.npy`` [P, n_u] (float64, the
  units of the trajectory files) and ``<split>.ids.npy`` [P] (int64 trajectory id of
  each pair), for the successful trajectories of the split in the manifest's order;
- ``pairs/index.json``: per split, the SHA-256 of the manifest's identity and of the
  split's id list, a fingerprint of the split's trajectory files (name, inode, size and
  modification time of each), the pair count and the SHA-256 of the three arrays.

A store is used only when all of that still matches: a trajectory file that was added,
re-solved, moved aside or rewritten, or a manifest that was extended, makes it stale, and
it is rebuilt from the files (each of which is checked against its own checksum while it
is read). A store whose arrays do not match their checksum is rebuilt the same way. The
files stay the source of truth; the store never replaces them.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import Callable, Optional

import numpy as np

from controllers.files import read_json, write_json_atomic

STORE_FORMAT = "pinpoint-pairs-v1"
STORE_DIR = "pairs"
_ARRAYS = ("states", "controls", "ids")
_HASH_BLOCK = 1 << 24  # bytes hashed per step, so checking a store needs no second copy


def _sha256(obj) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True).encode()).hexdigest()


def file_fingerprint(root: Path, ids: list) -> str:
    """SHA-256 over (name, inode, size, mtime_ns) of each trajectory file of ``ids`` (a
    missing file counts as missing). The campaign writes a file by atomic rename, so a
    rewritten file has a new inode even where mtime is coarse. Stat only, no reading."""
    h = hashlib.sha256()
    traj = Path(root) / "trajectories"
    for i in ids:
        name = f"{int(i):08d}.npz"
        try:
            st = os.stat(traj / name)
            h.update(f"{name}:{st.st_ino}:{st.st_size}:{st.st_mtime_ns};".encode())
        except FileNotFoundError:
            h.update(f"{name}:missing;".encode())
    return h.hexdigest()


def _array_file_checksum(path: Path) -> str:
    """SHA-256 of an .npy file's bytes, read in blocks."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while True:
            block = f.read(_HASH_BLOCK)
            if not block:
                return h.hexdigest()
            h.update(block)


def _expected(manifest: dict, root: Path, split: str) -> dict:
    ids = list(manifest["splits"][split])
    return {"identity": _sha256(manifest["identity"]), "split_ids": _sha256(ids),
            "files": file_fingerprint(root, ids)}


def store_status(root: Path, manifest: dict, split: str) -> str:
    """'fresh', 'missing', 'stale' (files or manifest changed) or 'damaged' (its arrays do
    not match their checksums) for ``split``'s store."""
    root = Path(root)
    entry = read_json(root / STORE_DIR / "index.json", {}).get("splits", {}).get(split)
    if not entry:
        return "missing"
    expected = _expected(manifest, root, split)
    if any(entry.get(k) != v for k, v in expected.items()):
        return "stale"
    for name in _ARRAYS:
        path = root / STORE_DIR / f"{split}.{name}.npy"
        if not path.exists() or _array_file_checksum(path) != entry["checksums"].get(name):
            return "damaged"
    return "fresh"


def build_split(root: Path, manifest: dict, split: str, read: Callable[[int], Optional[dict]],
                num_states: int, num_controls: int) -> dict:
    """Writes ``split``'s arrays from the trajectory files (``read(id)`` gives a record or
    None) and records them in index.json; returns the index entry.

    Streams: each file's arrays are appended to raw files, which are then copied into
    the .npy files in blocks, so the peak memory stays far below the store's size."""
    root = Path(root)
    out = root / STORE_DIR
    out.mkdir(exist_ok=True)
    expected = _expected(manifest, root, split)  # before reading: a file changed meanwhile makes it stale
    tag = f"{os.getpid()}"  # two builders of one folder never share a temporary file
    raw = {name: out / f".{split}.{name}.{tag}.raw" for name in _ARRAYS}
    widths = {"states": num_states, "controls": num_controls, "ids": 1}
    dtypes = {"states": np.float64, "controls": np.float64, "ids": np.int64}
    count = 0
    handles = {name: open(path, "wb") for name, path in raw.items()}
    try:
        for i in manifest["splits"][split]:
            rec = read(int(i))
            if rec is None or not rec["success"]:
                continue
            S = np.ascontiguousarray(rec["states"], dtype=np.float64)
            C = np.ascontiguousarray(rec["controls"], dtype=np.float64)
            handles["states"].write(S.tobytes())
            handles["controls"].write(C.tobytes())
            handles["ids"].write(np.full(len(S), int(i), dtype=np.int64).tobytes())
            count += len(S)
    finally:
        for f in handles.values():
            f.close()
    checksums = {}
    for name in _ARRAYS:
        shape = (count, widths[name]) if name != "ids" else (count,)
        src = np.memmap(raw[name], dtype=dtypes[name], mode="r", shape=shape) if count else np.zeros(shape, dtypes[name])
        final = out / f"{split}.{name}.npy"
        tmp = out / f".{split}.{name}.{tag}.tmp.npy"
        dst = np.lib.format.open_memmap(tmp, mode="w+", dtype=dtypes[name], shape=shape)
        rows = max(1, _HASH_BLOCK // (8 * widths[name]))
        for a in range(0, count, rows):
            dst[a:a + rows] = src[a:a + rows]
        dst.flush()
        del dst, src
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        os.replace(tmp, final)
        raw[name].unlink()
        checksums[name] = _array_file_checksum(final)
    entry = {**expected, "pairs": int(count), "checksums": checksums}
    index_path = out / "index.json"
    index = read_json(index_path, {}) or {}
    index.setdefault("format", STORE_FORMAT)
    index.setdefault("splits", {})[split] = entry
    write_json_atomic(index_path, index)
    return entry


def load_split(root: Path, split: str, mmap: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(states, controls, ids) of a fresh store (memory-mapped, read-only, when ``mmap``)."""
    out = Path(root) / STORE_DIR
    mode = "r" if mmap else None
    return tuple(np.load(out / f"{split}.{name}.npy", mmap_mode=mode, allow_pickle=False) for name in _ARRAYS)
