"""The preprocessing cache on disk: its layout, and `Cache`, the one reader of it.

`data.prepare` writes a cache; everything else opens it as a `Cache`, which reads the
manifest once and memory-maps each sequence's arrays once. A cache is self-contained: the
subject's body model (betas baked in) and UV layout are copied into it, so training,
evaluation and animation need only the cache directory. Layout (plain .npy files, so they can
be memory-mapped):

    CACHE/.lock                    held by the process preparing the cache (`files.owned_directory`)
    CACHE/settings.json            what the cache is for, written first (refuses a mismatch)
    CACHE/manifest.json            written last: its existence means the cache is complete
    CACHE/body/model.npz           the subject's body model (`body.io.save_body_model`)
    CACHE/body/uv.npz              its UV layout (`body.uv.save_uv_layout`)
    CACHE/<sequence>/poses.npy            (T,75) float32
    CACHE/<sequence>/heights.npy          (T,N) float32
    CACHE/<sequence>/points.npy           (T,P,3) float32
    CACHE/<sequence>/normals.npy          (T,P,3) float32
    CACHE/<sequence>/scan_vertices.npy    (sumV,3) float32, frame t = [offsets[t], offsets[t+1])
    CACHE/<sequence>/scan_vertex_offsets.npy  (T+1,) int64
    CACHE/<sequence>/scan_faces.npy       (sumF,3) int32, indices local to each frame
    CACHE/<sequence>/scan_face_offsets.npy    (T+1,) int64
    CACHE/<sequence>/sequence.json        written after the arrays: the sequence is finished

The manifest records the height range the ground-truth heights were searched on; a model
built for another range is refused (`Cache.check_model`).
"""

from __future__ import annotations

import dataclasses
import hashlib
import os
from pathlib import Path

import numpy as np

from autoavatar_jax import files
from autoavatar_jax.body.io import load_body_model
from autoavatar_jax.body.model import BodyModel
from autoavatar_jax.body.uv import UVLayout, load_uv_layout
from autoavatar_jax.data import formats
from autoavatar_jax.model.autoavatar import METHODS, BodyContext, ModelConfig, build_context

ARRAY_NAMES = (
    "poses", "heights", "points", "normals",
    "scan_vertices", "scan_vertex_offsets", "scan_faces", "scan_face_offsets",
)  # fmt: skip
MANIFEST = "manifest.json"
SETTINGS = "settings.json"
SEQUENCE_MARKER = "sequence.json"
FRAMES_DIR = "frames"
FRAME_NUMBERS = "frame_numbers.json"
BODY_MODEL = os.path.join("body", "model.npz")
UV_LAYOUT = os.path.join("body", "uv.npz")


def array_path(cache, name: str, array: str) -> str:
    return os.path.join(os.fspath(cache), name, f"{array}.npy")


def expected_shapes(num_frames: int, num_vertices: int, num_points: int) -> dict:
    """The shapes of a sequence's fixed-size arrays (the scan arrays' lengths are their
    offsets' last entries)."""
    return {
        "poses": (num_frames, 75),
        "heights": (num_frames, num_vertices),
        "points": (num_frames, num_points, 3),
        "normals": (num_frames, num_points, 3),
        "scan_vertex_offsets": (num_frames + 1,),
        "scan_face_offsets": (num_frames + 1,),
    }


def body_digest(model: BodyModel) -> str:
    """sha256 of a body's template vertices (N,3) float32 and faces (F,3) int32 bytes: what
    caches and runs record as the identity of the body they were made for."""
    digest = hashlib.sha256(np.asarray(model.v_template, np.float32).tobytes())
    digest.update(np.asarray(model.faces, np.int32).tobytes())
    return digest.hexdigest()


class Cache:
    """A finished preprocessing cache. FileNotFoundError when `path` holds none; ValueError,
    naming the file, when its manifest or an array is damaged or of another shape than the
    manifest's (every array's header is checked on opening)."""

    def __init__(self, path):
        self.path = Path(path).absolute()
        manifest = self.path / MANIFEST
        if not manifest.is_file():
            raise FileNotFoundError(
                f"{manifest} not found: {self.path} is not a finished preprocessing cache; run "
                "python -m autoavatar_jax.data.prepare (it resumes an interrupted run)"
            )
        self.manifest = files.read_json(manifest)
        self._arrays: dict[tuple[str, str], np.ndarray] = {}
        self._body: BodyModel | None = None
        self._contexts: dict[ModelConfig, BodyContext] = {}
        try:
            num_vertices = int(self.manifest["body_model"]["num_vertices"])
            num_points = int(self.manifest["settings"]["points"])
            frames = {name: int(record["frames"]) for name, record in self.sequences.items()}
        except (KeyError, TypeError, ValueError) as error:
            raise ValueError(f"{manifest} lacks a field a cache's manifest has ({error})") from error
        for name, num_frames in frames.items():
            shapes = expected_shapes(num_frames, num_vertices, num_points)
            for array in ARRAY_NAMES:
                self._arrays[name, array] = files.load_npy(array_path(self.path, name, array), "r", shapes.get(array))
            for array, offsets in (("scan_vertices", "scan_vertex_offsets"), ("scan_faces", "scan_face_offsets")):
                expected = (int(self._arrays[name, offsets][-1]), 3)
                if self._arrays[name, array].shape != expected:
                    raise ValueError(f"{array_path(self.path, name, array)} holds an array of shape "
                                     f"{self._arrays[name, array].shape}, its offsets say {expected}")

    def __repr__(self) -> str:
        return f"Cache({str(self.path)!r})"

    @property
    def subject(self) -> str:
        return self.manifest["subject"]

    @property
    def gender(self) -> str:
        return self.manifest["gender"]

    @property
    def data_root(self) -> str:
        return self.manifest["data_root"]

    @property
    def sequences(self) -> dict:
        """{name: {"frames", "source", "frame_numbers", "stats"}} in the cache's order."""
        return self.manifest["sequences"]

    @property
    def body_sha256(self) -> str:
        return self.manifest["body_model"]["sha256"]

    @property
    def height_range(self) -> tuple[float, float]:
        """(h_min, h_max) m: where the ground-truth heights were searched along the normals."""
        settings = self.manifest["settings"]
        return float(settings["h_min"]), float(settings["h_max"])

    def split(self, name: str) -> list[tuple[str, int, int]]:
        """The (sequence, start, stop) frame ranges of split `name` ('train', 'interpolation',
        'extrapolation')."""
        splits = self.manifest["split"]
        if name not in splits:
            raise ValueError(f"{self.path} has no split '{name}'; it has {', '.join(splits)}")
        return [(sequence, int(a), int(b)) for sequence, a, b in splits[name]]

    def array(self, name: str, array: str) -> np.ndarray:
        """One array of a sequence (`ARRAY_NAMES`), memory-mapped read-only."""
        if name not in self.sequences:
            raise KeyError(f"no sequence '{name}' in {self.path}; it has {', '.join(self.sequences)}")
        return self._arrays[name, array]

    def arrays(self, name: str) -> dict[str, np.ndarray]:
        """All of a sequence's arrays (shapes in the module docstring), memory-mapped."""
        return {array: self.array(name, array) for array in ARRAY_NAMES}

    def scan(self, name: str, t: int) -> tuple[np.ndarray, np.ndarray]:
        """The simplified scan of frame t of a sequence: vertices (V,3) float32, faces (F,3)
        int32."""
        arrays = self.arrays(name)
        num_frames = len(arrays["scan_vertex_offsets"]) - 1
        if not 0 <= t < num_frames:
            raise IndexError(f"frame {t} out of range for '{name}' with {num_frames} frames")
        v0, v1 = arrays["scan_vertex_offsets"][t : t + 2]
        f0, f1 = arrays["scan_face_offsets"][t : t + 2]
        return np.array(arrays["scan_vertices"][v0:v1]), np.array(arrays["scan_faces"][f0:f1])

    def body(self) -> BodyModel:
        """The subject's body model, as preprocessing posed it; refused when its content is
        not the one the manifest records."""
        if self._body is None:
            path = self.path / BODY_MODEL
            if not path.is_file():
                raise FileNotFoundError(f"{path} not found: {self.path} was prepared by an older version; "
                                        "prepare it again (python -m autoavatar_jax.data.prepare --force)")
            body = load_body_model(path)
            if body_digest(body) != self.body_sha256:
                raise ValueError(f"{path} is not the body model {self.path / MANIFEST} records "
                                 f"(sha256 {self.body_sha256[:12]}...); prepare the cache again")
            self._body = body
        return self._body

    def uv_layout(self) -> UVLayout:
        return load_uv_layout(self.path / UV_LAYOUT, self.body().num_vertices)

    def check_model(self, config: ModelConfig) -> None:
        """Raises a ValueError unless the model reads heights on the cache's height range."""
        if (config.h_min, config.h_max) != self.height_range:
            raise ValueError(
                f"{self.path} holds heights on [{self.height_range[0]}, {self.height_range[1]}] m, the model "
                f"encodes them on [{config.h_min}, {config.h_max}] m (model.h_min, model.h_max); prepare a cache "
                "for the model's range or build the model for the cache's"
            )

    def context(self, config: ModelConfig) -> BodyContext:
        """The BodyContext of the cache's body for a model (`model.autoavatar.build_context`),
        built once per cache for all methods: it does not depend on the method, and with the
        body prior building it measures the prior's bias by two root finds."""
        self.check_model(config)
        key = dataclasses.replace(config, method=METHODS[0])
        if key not in self._contexts:
            self._contexts[key] = build_context(self.body(), self.uv_layout(), config)
        return self._contexts[key]

    def registrations(self, names) -> tuple[dict | None, str | None]:
        """The registrations (L,V,3) of sequences `names`, frame-aligned with the cache, read
        from the data root; (None, why) when it has none (the volume change is then skipped)."""
        if self.gender not in ("male", "female", "m", "f"):
            return None, f"DFaust registrations exist for male and female subjects only, not '{self.gender}'"
        path = formats.registrations_path(self.data_root, self.gender)
        if not os.path.isfile(path):
            return None, f"no registrations file {path}"
        sequences = {s.name: s for s in formats.load_sequences(self.data_root, self.subject)}
        registrations = {}
        for name in names:
            source = self.sequences[name]["source"]
            registration = formats.read_registration(path, self.subject, source)
            if registration is None:
                return None, f"{path} holds no registration '{self.subject}_{source}'"
            registrations[name] = np.transpose(registration, (2, 0, 1))[sequences[name].pose_index]
        return registrations, None
