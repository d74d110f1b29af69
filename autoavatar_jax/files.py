"""The package's file access.

Writes are atomic: every file the package writes goes through `atomic_path`, so a killed
process leaves either the old file or the new one, never half of one, plus at most a
`.<name>.<hex>.tmp` file that the next run of the writer deletes (`remove_temporaries`).

Reads of JSON and arrays go through `read_json`, `read_json_lines`, `load_npy` and `load_npz`,
which name the file when it cannot be read. `owned_directory` gives one process at a time a
directory (a run, a cache, an experiment).
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import re
import uuid
import warnings
import zipfile
from pathlib import Path

import numpy as np

LOCK = ".lock"
_TEMPORARY = re.compile(r"^\..+\.tmp$")


@contextlib.contextmanager
def atomic_path(path):
    """Yields a temporary path next to `path`; moves it onto `path` once the block succeeds."""
    path = os.path.abspath(os.fspath(path))
    directory = os.path.dirname(path)
    os.makedirs(directory, exist_ok=True)
    # A fresh name opened normally (not mkstemp) so the file gets the usual umask permissions.
    tmp = os.path.join(directory, f".{os.path.basename(path)}.{uuid.uuid4().hex}.tmp")
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def write_text(path, text: str) -> None:
    with atomic_path(path) as tmp, open(tmp, "w") as f:
        f.write(text)


def write_json(path, record, indent: int = 2) -> None:
    write_text(path, json.dumps(record, indent=indent))


def write_npy(path, array) -> None:
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        np.save(f, array)


def write_npz(path, arrays: dict, compressed: bool = False) -> None:
    """arrays {name: array}; np.savez through a file object, so no '.npz' is appended."""
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        (np.savez_compressed if compressed else np.savez)(f, **arrays)


def is_temporary(name: str) -> bool:
    """Whether a file name is one of `atomic_path`'s temporaries."""
    return bool(_TEMPORARY.match(name))


def remove_temporaries(folder) -> int:
    """Deletes the `atomic_path` temporaries a killed writer left directly in `folder`;
    returns how many."""
    removed = 0
    if os.path.isdir(folder):
        for name in os.listdir(folder):
            if is_temporary(name):
                os.remove(os.path.join(folder, name))
                removed += 1
    return removed


class DirectoryBusy(ValueError):
    """Another live process owns the directory."""


@contextlib.contextmanager
def owned_directory(path):
    """Holds an exclusive OS lock (flock) on path/.lock for the block, creating the directory.
    The OS releases it when the process dies, so a killed owner never blocks the next one.
    Raises DirectoryBusy, naming the directory and the owner's pid, when another process
    holds it."""
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    lock = path / LOCK
    descriptor = os.open(lock, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(descriptor, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            owner = os.pread(descriptor, 32, 0).decode(errors="replace").strip() or "unknown"
            raise DirectoryBusy(f"{path} is in use by process {owner} (it holds {lock}); wait for it to "
                                "finish, or choose another directory") from None
        os.ftruncate(descriptor, 0)
        os.pwrite(descriptor, f"{os.getpid()}\n".encode(), 0)
        yield path
    finally:
        os.close(descriptor)


def read_json(path):
    """The JSON value in `path`. FileNotFoundError when it is missing; ValueError, naming
    the file, when it is not valid JSON (a truncated or damaged file)."""
    path = Path(path)
    try:
        text = path.read_text()
    except UnicodeDecodeError as error:
        raise ValueError(f"{path} is not a text file ({error})") from error
    try:
        return json.loads(text)
    except json.JSONDecodeError as error:
        raise ValueError(f"{path} is not valid JSON ({error}); the file is damaged or was cut short") from error


def read_json_lines(path) -> list:
    """The JSON values, one a line, of `path` ([] when it is missing). A torn last line (a
    process killed while appending) is dropped with a warning; a damaged line before it is a
    ValueError naming the file and line."""
    path = Path(path)
    if not path.exists():
        return []
    lines = path.read_text().splitlines()
    values = []
    for number, line in enumerate(lines, start=1):
        if not line.strip():
            continue
        try:
            values.append(json.loads(line))
        except json.JSONDecodeError as error:
            if number == len(lines):
                warnings.warn(f"{path}: dropped its last line, cut short ({error})", stacklevel=2)
                break
            raise ValueError(f"{path} line {number} is not valid JSON ({error})") from error
    return values


def load_npy(path, mmap_mode=None, shape: tuple | None = None) -> np.ndarray:
    """The array in the .npy file `path` (memory-mapped with mmap_mode 'r'); with `shape`, it
    must have it. FileNotFoundError when missing; ValueError naming the file when it is
    damaged, cut short, or of another shape."""
    path = Path(path)
    try:
        array = np.load(path, mmap_mode=mmap_mode, allow_pickle=False)
    except FileNotFoundError:
        raise
    except (ValueError, OSError, EOFError) as error:
        raise ValueError(f"{path} is not a readable .npy array ({error}); the file is damaged or was cut "
                         "short") from error
    if shape is not None and tuple(array.shape) != tuple(shape):
        raise ValueError(f"{path} holds an array of shape {tuple(array.shape)}, expected {tuple(shape)}")
    return array


def load_npz(path, keys=None) -> dict:
    """{name: array} of the .npz file `path`: every array, or those of `keys` that it holds
    (others, such as pickled objects, are never read). FileNotFoundError when missing;
    ValueError naming the file when it is not an archive, damaged or cut short."""
    path = Path(path)
    try:
        data = np.load(path, allow_pickle=False)
        if not isinstance(data, np.lib.npyio.NpzFile):
            raise ValueError("it holds a single array, not an archive of named arrays")
        with data:
            return {key: data[key] for key in data.files if keys is None or key in keys}
    except FileNotFoundError:
        raise
    except (ValueError, OSError, EOFError, zipfile.BadZipFile) as error:
        raise ValueError(f"{path} is not a readable .npz archive ({error}); the file is damaged or was cut "
                         "short") from error


def describe_error(error: Exception) -> str:
    """One line for a command-line error: an OSError names its path and the system's reason
    ('/runs/x: Read-only file system'); anything else is its message."""
    if isinstance(error, OSError) and error.filename is not None and error.strerror:
        return f"{error.filename}: {error.strerror}"
    return str(error)
