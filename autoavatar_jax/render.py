"""Headless pictures: software-rendered meshes, side-by-side panels, GIFs, error-vs-rollout plots.

`render_mesh` is a numpy rasteriser (no OpenGL, no display): perspective projection, a z-buffer
and smooth two-sided Lambert shading (a headlight plus a weak fill light), so that the soft
tissue bumps of a predicted or scanned body read clearly. Everything is deterministic: the same
inputs give the same pixels.

    camera = camera_for([predicted, scan])           # one framing for both meshes
    panel = side_by_side([render_mesh(predicted, body_faces, camera),
                          render_mesh(scan, scan_faces, camera)], ["prediction", "scan"])
    save_png("frame.png", panel)

Camera convention: `Camera.up` is the world direction that appears upwards, `fov_deg` is the
vertical field of view, and pixel (row i, column j) has its centre at image coordinates
(x, y) = (j + 0.5, i + 0.5), x to the right and y downwards. Files are written atomically (a
temporary file in the same folder, then `os.replace`).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import NamedTuple

import numpy as np
from matplotlib import colormaps
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from PIL import Image, ImageDraw, ImageFont

from autoavatar_jax import files

_AMBIENT = 0.15
_HEADLIGHT = 0.65
_FILL = 0.2
# From the upper left, on the camera's side, in camera coordinates (x right, y up, z forward).
_FILL_DIRECTION = np.array([-1.0, 1.0, -1.0]) / np.sqrt(3.0)
# Candidate (triangle, pixel) pairs tested at once: bounds the rasteriser's memory (~100 MB).
_CHUNK_PAIRS = 1 << 20
# Barycentric slack, so pixel centres exactly on an edge shared by two triangles are not lost
# to rounding in both.
_INSIDE_TOLERANCE = 1e-9
# Fraction of the image's limiting dimension that `camera_for` lets the meshes span.
_FRAME_FILL = 0.9

METRIC_LABELS = {
    "scan_to_pred_mm": "scan-to-prediction (mm)",
    "volume_change_mse": "volume-change MSE",
}


class Camera(NamedTuple):
    """A pinhole camera: eye (3,), target (3,), up (3,), vertical fov in degrees, image size."""

    eye: np.ndarray
    target: np.ndarray
    up: np.ndarray
    fov_deg: float
    width: int
    height: int


def _unit(vector: np.ndarray, what: str) -> np.ndarray:
    norm = np.linalg.norm(vector)
    if not norm > 1e-12:
        raise ValueError(f"{what} is degenerate: {vector}")
    return vector / norm


def _camera_axes(camera: Camera) -> np.ndarray:
    """(3,3) rows: right, up and forward (eye to target) unit vectors of the camera."""
    eye, target, up = (np.asarray(v, np.float64) for v in (camera.eye, camera.target, camera.up))
    forward = _unit(target - eye, "camera target - eye")
    right = _unit(np.cross(forward, up), "view direction x camera up")
    return np.stack([right, np.cross(right, forward), forward])


def _focal_px(camera: Camera) -> float:
    return 0.5 * camera.height / np.tan(np.radians(camera.fov_deg) / 2.0)


def _points(vertices, name: str) -> np.ndarray:
    array = np.asarray(vertices, dtype=np.float64)
    if array.ndim != 2 or array.shape[1] != 3:
        raise ValueError(f"{name} must have shape (V,3), got {array.shape}")
    return array


def project(points, camera: Camera) -> tuple[np.ndarray, np.ndarray]:
    """Image coordinates (N,2) (x right, y down, in pixels) and depths (N,) of points (N,3).

    Depth is the distance along the viewing direction; points at or behind the eye plane
    (depth <= 0) get non-finite image coordinates.
    """
    cam = (_points(points, "points") - np.asarray(camera.eye, np.float64)) @ _camera_axes(camera).T
    return _image_xy(cam, camera), cam[:, 2]


def _image_xy(cam: np.ndarray, camera: Camera) -> np.ndarray:
    focal = _focal_px(camera)
    with np.errstate(divide="ignore", invalid="ignore"):
        scale = np.where(cam[:, 2] > 0, focal / cam[:, 2], np.nan)
    x = 0.5 * camera.width + cam[:, 0] * scale
    y = 0.5 * camera.height - cam[:, 1] * scale
    return np.stack([x, y], axis=1)


def camera_for(vertices, width: int = 384, height: int = 512, azimuth_deg: float = 20.0,
               elevation_deg: float = 10.0, fov_deg: float = 30.0, up=(0.0, 1.0, 0.0)) -> Camera:
    """A camera framing the union bounding box of a mesh (V,3) or several (a list, or (T,V,3)).

    Framing all meshes of a sequence at once gives every frame of a GIF the same camera. The
    view direction is set by azimuth (about `up`) and elevation (towards `up`, |elevation| < 90);
    azimuth 0 looks at the front, the side that `x × up` points to (+z for y-up, -y for z-up), so
    +x appears on the right. The distance makes every corner of the box project inside the
    central `_FRAME_FILL` of the image, hence every vertex too.
    """
    if isinstance(vertices, np.ndarray):
        points = np.asarray(vertices, np.float64).reshape(-1, 3)
    else:
        meshes = [np.asarray(mesh, np.float64).reshape(-1, 3) for mesh in vertices]
        points = np.concatenate(meshes) if meshes else np.empty((0, 3))
    if not len(points):
        raise ValueError("camera_for needs at least one vertex")
    lower, upper = points.min(axis=0), points.max(axis=0)
    centre = 0.5 * (lower + upper)

    up = _unit(np.asarray(up, np.float64), "up")
    front = np.cross([1.0, 0.0, 0.0], up)
    if np.linalg.norm(front) < 1e-9:  # up is along x: the x × up rule has no answer
        front = np.array([0.0, 0.0, 1.0])
    front = _unit(front, "front")
    side = np.cross(up, front)
    azimuth, elevation = np.radians(azimuth_deg), np.radians(elevation_deg)
    around = np.cos(azimuth) * front + np.sin(azimuth) * side
    to_eye = np.cos(elevation) * around + np.sin(elevation) * up

    axes = _camera_axes(Camera(centre + to_eye, centre, up, fov_deg, width, height))
    corners = np.stack(np.meshgrid(*zip(lower, upper), indexing="ij"), axis=-1).reshape(-1, 3)
    corners -= centre
    x, y, towards_eye = corners @ axes[0], corners @ axes[1], corners @ to_eye
    tan_v = _FRAME_FILL * np.tan(np.radians(fov_deg) / 2.0)
    tan_h = tan_v * width / height
    # Corner c at depth D - towards_eye must satisfy |x| <= tan_h * depth and |y| <= tan_v * depth.
    distance = np.max(towards_eye + np.maximum(np.abs(x) / tan_h, np.abs(y) / tan_v))
    # Keep the eye outside the bounding sphere, so nothing lies behind it even for a flat box.
    distance = max(distance, 1.1 * np.linalg.norm(upper - centre), 1e-6)
    return Camera(centre + distance * to_eye, centre, up, float(fov_deg), int(width), int(height))


class _Fragments(NamedTuple):
    pixel: np.ndarray  # (N,) flat pixel index, row * width + column
    face: np.ndarray  # (N,) face index
    weights: np.ndarray  # (N,3) perspective-correct barycentric weights of the face's corners


def _rasterise(cam: np.ndarray, faces: np.ndarray, camera: Camera) -> _Fragments:
    """The nearest fragment of every covered pixel, for vertices in camera coordinates."""
    width, height = camera.width, camera.height
    depth = cam[:, 2][faces]
    # No near-plane clipping: a triangle reaching the eye plane is dropped whole.
    in_front = np.all(depth > 0, axis=1)
    faces, depth = faces[in_front], depth[in_front]
    face_ids = np.flatnonzero(in_front)
    xy = _image_xy(cam, camera)[faces]  # (F,3,2)
    x, y = xy[..., 0], xy[..., 1]

    # Pixel centres j + 0.5 in [min x, max x] are columns ceil(min x - 0.5) .. floor(max x - 0.5).
    x_lo = np.maximum(np.ceil(x.min(axis=1) - 0.5), 0)
    x_hi = np.minimum(np.floor(x.max(axis=1) - 0.5), width - 1)
    y_lo = np.maximum(np.ceil(y.min(axis=1) - 0.5), 0)
    y_hi = np.minimum(np.floor(y.max(axis=1) - 0.5), height - 1)
    area = (x[:, 1] - x[:, 0]) * (y[:, 2] - y[:, 0]) - (x[:, 2] - x[:, 0]) * (y[:, 1] - y[:, 0])
    keep = (x_lo <= x_hi) & (y_lo <= y_hi) & (np.abs(area) > 1e-12)
    x, y, depth, area, face_ids = x[keep], y[keep], depth[keep], area[keep], face_ids[keep]
    x_lo, y_lo = x_lo[keep].astype(np.int64), y_lo[keep].astype(np.int64)
    box_w = x_hi[keep].astype(np.int64) - x_lo + 1
    counts = box_w * (y_hi[keep].astype(np.int64) - y_lo + 1)

    # Corner weights are affine in the pixel centre: w_k = a_k x + b_k y + c_k; w_2 = 1 - w_0 - w_1.
    (x0, x1, x2), (y0, y1, y2) = x.T, y.T
    a = np.stack([y1 - y2, y2 - y0], axis=1) / area[:, None]
    b = np.stack([x2 - x1, x0 - x2], axis=1) / area[:, None]
    c = np.stack([x1 * y2 - x2 * y1, x2 * y0 - x0 * y2], axis=1) / area[:, None]
    inverse_depth = 1.0 / depth

    pieces = []
    first_pair = np.cumsum(counts) - counts
    # A face starts a new chunk once the pairs before it pass a multiple of _CHUNK_PAIRS.
    bounds = np.flatnonzero(np.diff(first_pair // _CHUNK_PAIRS)) + 1
    for chunk in np.split(np.arange(len(counts)), bounds):
        if not len(chunk):
            continue
        local = np.repeat(chunk, counts[chunk])
        offset = np.arange(len(local)) - (first_pair[local] - first_pair[chunk[0]])
        column = x_lo[local] + offset % box_w[local]
        row = y_lo[local] + offset // box_w[local]
        px, py = column + 0.5, row + 0.5
        w0 = a[local, 0] * px + b[local, 0] * py + c[local, 0]
        w1 = a[local, 1] * px + b[local, 1] * py + c[local, 1]
        w2 = 1.0 - w0 - w1
        inside = np.minimum(np.minimum(w0, w1), w2) >= -_INSIDE_TOLERANCE
        local, weights = local[inside], np.stack([w0[inside], w1[inside], w2[inside]], axis=1)
        # 1 / depth is affine in screen space, so it interpolates with the screen-space weights.
        weights *= inverse_depth[local]
        pieces.append((row[inside] * width + column[inside], local, weights))
    if not pieces:
        return _Fragments(np.empty(0, np.int64), np.empty(0, np.int64), np.empty((0, 3)))
    pixel, local, weights = (np.concatenate(parts) for parts in zip(*pieces))

    # Nearest = largest 1 / depth; lexsort is stable, so ties go to the lower face index.
    inverse = weights.sum(axis=1)
    order = np.lexsort((-inverse, pixel))
    first = np.ones(len(order), bool)
    first[1:] = pixel[order[1:]] != pixel[order[:-1]]
    nearest = order[first]
    weights = weights[nearest] / inverse[nearest, None]
    return _Fragments(pixel[nearest], face_ids[local[nearest]], weights)


def _facing_vertex_normals(cam: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(V,3) area-weighted vertex normals, camera coordinates, from faces turned towards the eye.

    Turning every face towards the eye before averaging makes the normals independent of the
    winding, so an inconsistently wound prediction still gets smooth normals instead of
    neighbours that cancel out.
    """
    corners = cam[faces]
    normals = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    # The eye is the origin, so a face looks away from it when n . centroid > 0.
    away = np.einsum("ij,ij->i", normals, corners.sum(axis=1)) > 0
    normals[away] *= -1.0
    flat = faces.ravel()
    return np.stack([np.bincount(flat, weights=np.repeat(normals[:, k], 3), minlength=len(cam))
                     for k in range(3)], axis=1)


def _unit_rows(vectors: np.ndarray) -> np.ndarray:
    return vectors / np.maximum(np.linalg.norm(vectors, axis=1, keepdims=True), 1e-300)


def render_mesh(vertices, faces, camera: Camera, color=(0.75, 0.78, 0.85), vertex_colors=None,
                background=(1.0, 1.0, 1.0)) -> np.ndarray:
    """An (H,W,3) uint8 picture of the mesh vertices (V,3), faces (F,3) seen by `camera`.

    The surface colour is `color` (3,) or `vertex_colors` (V,3), both in [0,1], interpolated
    across faces and shaded by per-vertex normals. Lighting is two-sided (|n . l|) and faces are
    rasterised whatever their winding, since predicted meshes may be inconsistently wound:
    flipping any faces leaves the picture unchanged. Triangles reaching the eye plane are not
    drawn. A mesh without faces gives the background.
    """
    vertices = _points(vertices, "vertices")
    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    if len(faces) and (faces.min() < 0 or faces.max() >= len(vertices)):
        raise ValueError(f"faces index {len(vertices)} vertices out of range")
    if vertex_colors is not None:
        vertex_colors = np.asarray(vertex_colors, np.float64)
        if vertex_colors.shape != vertices.shape:
            raise ValueError(
                f"vertex_colors must have shape {vertices.shape}, got {vertex_colors.shape}"
            )
    width, height = int(camera.width), int(camera.height)
    image = np.empty((height * width, 3))
    image[:] = np.asarray(background, np.float64)

    cam = (vertices - np.asarray(camera.eye, np.float64)) @ _camera_axes(camera).T
    # Sorting each face's corners forgets its winding, so flipped faces give identical pixels.
    faces = np.sort(faces, axis=1)
    fragments = _rasterise(cam, faces, camera)
    if len(fragments.pixel):
        corners = faces[fragments.face]  # (N,3)
        weights = fragments.weights[..., None]

        def interpolate(per_vertex):
            return np.sum(weights * per_vertex[corners], axis=1)

        normal = _unit_rows(interpolate(_facing_vertex_normals(cam, faces)))
        to_eye = -_unit_rows(interpolate(cam))
        shade = (_AMBIENT + _HEADLIGHT * np.abs(np.einsum("ij,ij->i", normal, to_eye))
                 + _FILL * np.abs(normal @ _FILL_DIRECTION))
        base = np.asarray(color, np.float64) if vertex_colors is None else interpolate(vertex_colors)
        image[fragments.pixel] = base * shade[:, None]
    return np.round(np.clip(image, 0.0, 1.0) * 255.0).astype(np.uint8).reshape(height, width, 3)


def error_colors(values, vmax: float, cmap: str = "viridis") -> np.ndarray:
    """(V,3) colours in [0,1] of per-vertex errors (V,): 0 is dark, vmax and above bright."""
    if not vmax > 0:
        raise ValueError(f"vmax must be positive, got {vmax}")
    return colormaps[cmap](np.clip(np.asarray(values, np.float64) / vmax, 0.0, 1.0))[:, :3]


def _pil_image(image) -> Image.Image:
    array = np.asarray(image)
    if array.dtype != np.uint8 or array.ndim != 3 or array.shape[2] != 3:
        raise ValueError(f"expected an (H,W,3) uint8 image, got {array.dtype} {array.shape}")
    return Image.fromarray(array)


def _wrapped(text: str, font, width: float) -> list[str]:
    """text broken at spaces into lines no wider than width pixels (a word wider stays whole)."""
    lines = []
    for word in text.split():
        if lines and font.getlength(f"{lines[-1]} {word}") <= width:
            lines[-1] = f"{lines[-1]} {word}"
        else:
            lines.append(word)
    return lines or [""]


def side_by_side(images: Sequence[np.ndarray], labels: Sequence[str] | None = None) -> np.ndarray:
    """Images (H_i,W_i,3) uint8 placed left to right on white, with `labels` centred above them,
    each broken into as many lines as its image's width needs.

    Shorter images are padded below to the tallest: the result is (max H_i + band, sum W_i, 3),
    with no band when `labels` is None.
    """
    panels = [_pil_image(image) for image in images]
    if not panels:
        raise ValueError("side_by_side needs at least one image")
    if labels is not None and len(labels) != len(panels):
        raise ValueError(f"{len(labels)} labels for {len(panels)} images")
    height = max(panel.height for panel in panels)
    font_size = max(12, height // 32)
    font = ImageFont.load_default(size=font_size)
    padding = font_size // 3
    line_height = font.getbbox("Ag")[3] + padding
    if labels is None:
        lines, band = [[] for _ in panels], 0
    else:
        lines = [_wrapped(label, font, panel.width - 2 * padding) for label, panel in zip(labels, panels)]
        band = max(len(label_lines) for label_lines in lines) * line_height + padding
    canvas = Image.new("RGB", (sum(panel.width for panel in panels), height + band), "white")
    draw = ImageDraw.Draw(canvas)
    left = 0
    for panel, label_lines in zip(panels, lines):
        canvas.paste(panel, (left, band))
        for row, line in enumerate(label_lines):
            text_left, _, text_right, _ = draw.textbbox((0, 0), line, font=font)
            draw.text((left + (panel.width - (text_right - text_left)) / 2 - text_left, padding + row * line_height),
                      line, fill="black", font=font)
        left += panel.width
    return np.asarray(canvas)


def save_png(path, image: np.ndarray) -> None:
    """Writes an (H,W,3) uint8 image as PNG."""
    picture = _pil_image(image)
    with files.atomic_path(path) as tmp:
        picture.save(tmp, format="PNG")


def save_gif(path, frames: Sequence[np.ndarray], fps: float = 15) -> None:
    """Writes frames (H,W,3) uint8, all the same size, as a GIF that loops forever.

    Each frame gets its own adaptive palette. Pillow merges consecutive identical frames into one
    frame shown for their total duration, so such a sequence reads back with fewer frames.
    """
    pictures = [_pil_image(frame) for frame in frames]
    if not pictures:
        raise ValueError("save_gif needs at least one frame")
    sizes = sorted({picture.size for picture in pictures})
    if len(sizes) > 1:
        raise ValueError(f"GIF frames differ in size (W,H): {sizes}")
    if not fps > 0:
        raise ValueError(f"fps must be positive, got {fps}")
    with files.atomic_path(path) as tmp:
        pictures[0].save(tmp, format="GIF", save_all=True, append_images=pictures[1:],
                         duration=round(1000.0 / fps), loop=0)


def _finite_series(series: Mapping) -> tuple[list[int], list[float]]:
    points = []
    for step, value in series.items():
        if int(step) < 1:
            raise ValueError(f"rollout steps must be >= 1 for the log axis, got {step!r}")
        if value is not None and np.isfinite(value):
            points.append((int(step), float(value)))
    points.sort()
    return [step for step, _ in points], [value for _, value in points]


def plot_error_vs_rollout(results: Mapping, path, metrics=("scan_to_pred_mm", "volume_change_mse"),
                          sets=("interpolation", "extrapolation")) -> None:
    """Plots errors against rollout length as a PNG: one subplot per (metric row, set column).

    `results` is {set: {method: {metric: {"1": value, "2": value, ...}}}} with rollout steps as
    string keys. Missing sets, methods, metrics or steps, and None or non-finite values, are
    skipped. Each method keeps its colour and marker across subplots, named once in a legend
    below them (the rows' names are long: a legend in each subplot covered its lines).
    """
    methods = list(dict.fromkeys(method for name in sets for method in results.get(name, {})))
    style = {method: (f"C{i % 10}", "osD^vPX*"[i % 8]) for i, method in enumerate(methods)}
    figure = Figure(figsize=(5.0 * len(sets), 3.6 * len(metrics) + 0.25 * len(methods)), layout="constrained")
    axes = figure.subplots(len(metrics), len(sets), squeeze=False)
    for row, metric in enumerate(metrics):
        for column, name in enumerate(sets):
            ax = axes[row, column]
            ticks = set()
            for method, by_metric in results.get(name, {}).items():
                steps, values = _finite_series(by_metric.get(metric) or {})
                if steps:
                    color, marker = style[method]
                    ax.plot(steps, values, color=color, marker=marker, label=method)
                    ticks.update(steps)
            if ticks:
                ax.set_xscale("log", base=2)
                ax.set_xticks(sorted(ticks), [str(step) for step in sorted(ticks)])
                ax.minorticks_off()
            else:
                ax.text(0.5, 0.5, "no data", ha="center", va="center", transform=ax.transAxes)
                ax.set_xticks([])
                ax.set_yticks([])
            ax.set_title(f"{name}: {METRIC_LABELS.get(metric, metric)}")
            ax.set_xlabel("rollout length (steps)")
            ax.set_ylabel(METRIC_LABELS.get(metric, metric))
            ax.grid(True, alpha=0.3)
    handles = [Line2D([], [], color=color, marker=marker, label=method) for method, (color, marker) in style.items()]
    if handles:
        figure.legend(handles=handles, loc="outside lower center", fontsize="small")
    with files.atomic_path(path) as tmp:
        figure.savefig(tmp, format="png", dpi=100)
