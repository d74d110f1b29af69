"""Atomic writes: every file the package writes goes through `atomic_path`, so a killed
process leaves either the old file or the new one, never half of one, plus at most a
`.<name>.<hex>.tmp` file that the next run of the writer may delete."""

from __future__ import annotations

import contextlib
import json
import os
import uuid

import numpy as np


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
