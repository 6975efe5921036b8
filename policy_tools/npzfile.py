"""A plain, pickle-free container for the project's model files (TPMs and policies).

A file is a numpy ``.npz`` archive: named arrays plus one ``meta`` entry holding a JSON document with
the file kind (``format``) and its ``version``.  Loading never unpickles (``allow_pickle=False``), and
every way a file can be wrong (missing, not a zip, truncated, another kind or version, a missing or
malformed array, an array header claiming more than the file holds or the memory budget allows) raises
:class:`ModelFileError` naming the file and the field.
"""
from __future__ import annotations

import hashlib
import json
import math
import os
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from .checks import BudgetError, require_memory


class ModelFileError(ValueError):
    """A TPM or policy file that cannot be used, with the reason."""


def sha256_of(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def save(path: str | Path, kind: str, version: int, meta: dict[str, Any], arrays: dict[str, np.ndarray]) -> None:
    """Write ``arrays`` and ``meta`` (JSON-serialisable) to ``path`` atomically."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    doc = {"format": kind, "version": version, **meta}
    tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")  # per process: two solving the same file do not collide
    try:
        with open(tmp, "wb") as f:
            np.savez_compressed(f, meta=np.array(json.dumps(doc, sort_keys=True)), **arrays)
        tmp.replace(path)
    except BaseException:  # a full disk, a signal: no half-written file is left behind
        tmp.unlink(missing_ok=True)
        raise


def check_sizes(path: str | Path, kind: str = "model") -> None:
    """Read each array's ``.npy`` header (not its data) and refuse, before anything is allocated, a header
    that claims more bytes than its archive member holds, or arrays over the memory budget."""
    total = 0
    try:
        with zipfile.ZipFile(path) as zf:
            for info in zf.infolist():
                with zf.open(info) as f:
                    fmt = np.lib.format
                    read = fmt.read_array_header_1_0 if fmt.read_magic(f) == (1, 0) else fmt.read_array_header_2_0
                    shape, _, dtype = read(f)
                    need = math.prod(shape) * dtype.itemsize
                    if f.tell() + need > info.file_size:
                        name = info.filename.removesuffix(".npy")
                        raise ModelFileError(f"{path}: array '{name}' claims shape {shape} of {dtype} "
                                             f"({need:,} bytes) but the file holds {info.file_size - f.tell():,} "
                                             f"bytes of it: corrupt {kind} file")
                    total += need
    except ModelFileError:
        raise
    except (zipfile.BadZipFile, EOFError, OSError, ValueError, KeyError) as exc:
        raise ModelFileError(f"{path}: corrupt or truncated {kind} file ({type(exc).__name__}: {exc})") from None
    try:
        require_memory(total, f"{path}: its arrays")
    except BudgetError as exc:
        raise ModelFileError(str(exc)) from None


def open_npz(path: str | Path, kind: str = "model") -> "np.lib.npyio.NpzFile":
    """``np.load`` of an archive whose sizes :func:`check_sizes` accepted (no pickles)."""
    check_sizes(path, kind)
    return np.load(path, allow_pickle=False)


def load(path: str | Path, kind: str, version: int, required: dict[str, str]) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """Read a file written by :func:`save`; ``required`` maps array names to their dtype kind ('f', 'i', 'u')."""
    path = Path(path)
    if not path.is_file():
        raise ModelFileError(f"{path}: no such {kind} file")
    try:
        with open_npz(path, kind) as z:
            names = set(z.files)
            if "meta" not in names:
                raise ModelFileError(f"{path}: not a {kind} file (no 'meta' entry)")
            meta = json.loads(str(z["meta"]))
            arrays = {n: z[n] for n in names - {"meta"}}
    except ModelFileError:
        raise
    except (zipfile.BadZipFile, EOFError, OSError, ValueError, KeyError, json.JSONDecodeError) as exc:
        raise ModelFileError(f"{path}: corrupt or truncated {kind} file ({type(exc).__name__}: {exc})") from None
    if meta.get("format") != kind:
        raise ModelFileError(f"{path}: field 'format' is {meta.get('format')!r}, expected {kind!r}")
    if meta.get("version") != version:
        raise ModelFileError(
            f"{path}: field 'version' is {meta.get('version')!r}; this policy_tools reads {kind} version {version}"
        )
    for name, dtype_kind in required.items():
        if name not in arrays:
            raise ModelFileError(f"{path}: missing array '{name}'")
        if arrays[name].dtype.kind not in dtype_kind:
            raise ModelFileError(f"{path}: array '{name}' has dtype {arrays[name].dtype}, expected kind {dtype_kind!r}")
    return meta, arrays


def require_shape(path: str | Path, name: str, array: np.ndarray, shape: tuple[int, ...]) -> None:
    if array.shape != tuple(shape):
        raise ModelFileError(f"{path}: array '{name}' has shape {array.shape}, but its grids need {tuple(shape)}")
