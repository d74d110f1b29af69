"""AutoAvatar's evaluation metrics (Bai et al., ECCV 2022, Sec. 4), on the host in float64 numpy.

* **Scan-to-prediction distance** (:func:`scan_to_prediction_mm`): the mean, over the vertices
  of the simplified scan, of the exact Euclidean distance to the closest point of the predicted
  mesh, in millimetres.
* **Volume change** (:func:`inside_fractions`, :func:`volume_change_mse`): for every
  registration vertex, the fraction of ``count`` points drawn uniformly in a cube around it
  (:func:`cube_offsets`, 10 points in 5 cm by default) that lie inside the surface; the change
  of that fraction between adjacent frames is computed for the scan (inside test
  :func:`scan_inside`, valid for open scans) and for the prediction, and the metric is the mean
  squared difference of the two changes over frames and kept vertices (head, hands and feet
  excluded by a mask).

Closest points (:func:`closest_distances`) are exact, not sampled: libigl's axis-aligned
bounding-box tree finds every point's closest triangle (``igl.point_mesh_squared_distance``).
Which feature of that triangle holds the closest point, and so the pseudo-normal of the inside
test, comes from Ericson's closest point on a triangle (*Real-Time Collision Detection*,
Sec. 5.1.5), vectorised over the points (:func:`point_triangle_distance`).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import igl
import jax
import numpy as np

__all__ = [
    "closest_distances",
    "cube_offsets",
    "inside_fractions",
    "point_triangle_distance",
    "scan_inside",
    "scan_to_prediction_mm",
    "volume_change_mse",
]

InsideFn = Callable[[np.ndarray], np.ndarray]

# A triangle whose doubled area is below this fraction of its longest edge squared is treated
# as the union of its edges: all its points lie within this fraction of the longest edge from
# that edge, so the distance error is at most this fraction of the longest edge, whereas the
# barycentric region tests would divide by an area that is mostly rounding noise.
_DEGENERATE_SINE = 1e-12

# Region codes returned by _closest_on_triangles: the face, its corners, its edges.
_FACE, _VERTEX_A, _VERTEX_B, _VERTEX_C, _EDGE_AB, _EDGE_BC, _EDGE_CA = range(7)


def _dot(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    return np.einsum("ij,ij->i", x, y)


def _check_points(name: str, array, rows: str, *, allow_empty: bool = True) -> np.ndarray:
    """``array`` as a finite float64 ``(rows, 3)`` array, or a ValueError naming ``name``."""
    array = np.asarray(array, dtype=np.float64)
    if array.ndim != 2 or array.shape[1] != 3:
        raise ValueError(f"{name} must be ({rows},3), got {array.shape}")
    if not allow_empty and len(array) == 0:
        raise ValueError(f"{name} is empty")
    nans = int(np.isnan(array).sum())
    if nans:
        raise ValueError(f"{name} holds {nans} NaN values")
    infinite = int(np.isinf(array).sum())
    if infinite:
        raise ValueError(f"{name} holds {infinite} infinite values")
    return array


def _check_faces(name: str, faces, num_vertices: int, vertices_name: str) -> np.ndarray:
    """``faces`` as an int ``(F, 3)`` array indexing ``num_vertices`` vertices."""
    faces = np.asarray(faces)
    if faces.ndim != 2 or faces.shape[1] != 3:
        raise ValueError(f"{name} must be (F,3), got {faces.shape}")
    if faces.size and not np.issubdtype(faces.dtype, np.integer):
        raise ValueError(f"{name} must hold integer vertex indices, got dtype {faces.dtype}")
    faces = faces.astype(np.intp)
    if faces.size and (faces.min() < 0 or faces.max() >= num_vertices):
        bad = faces.min() if faces.min() < 0 else faces.max()
        raise ValueError(
            f"{name} indexes vertex {bad} but {vertices_name} has {num_vertices} vertices"
        )
    return faces


def _closest_on_segments(points: np.ndarray, a: np.ndarray, b: np.ndarray):
    """Closest points ``(P, 3)`` on segments ``a``-``b`` and their parameters ``t`` in [0, 1]."""
    ab = b - a
    length2 = _dot(ab, ab)
    # A zero-length segment is its point a (t = 0).
    t = np.divide(_dot(points - a, ab), length2, out=np.zeros(len(points)), where=length2 > 0)
    t = np.clip(t, 0.0, 1.0)
    return a + t[:, None] * ab, t


def _closest_on_triangles(points: np.ndarray, triangles: np.ndarray):
    """Closest points ``(P, 3)`` of each point on its own triangle, and the region ``(P,)``.

    The region (``_FACE``, ``_VERTEX_*`` or ``_EDGE_*``) is the triangle feature that holds the
    closest point; it selects the pseudo-normal in :func:`scan_inside`.
    """
    a, b, c = triangles[:, 0], triangles[:, 1], triangles[:, 2]
    ab, ac, bc = b - a, c - a, c - b
    ap, bp, cp = points - a, points - b, points - c
    d1, d2 = _dot(ab, ap), _dot(ac, ap)
    d3, d4 = _dot(ab, bp), _dot(ac, bp)
    d5, d6 = _dot(ab, cp), _dot(ac, cp)
    n = np.cross(ab, ac)
    nn = _dot(n, n)
    # Ericson's unoptimised (cross-product) form of the scaled barycentrics: its rounding error
    # is smaller than that of the d1*d4 - d3*d2 form by the sine of the triangle's angle.
    va = _dot(n, np.cross(bp, cp))
    vb = _dot(n, np.cross(cp, ap))
    vc = _dot(n, np.cross(ap, bp))

    # Ericson's tests, in his order: the first region that matches wins.
    region = np.select(
        [
            (d1 <= 0) & (d2 <= 0),
            (d3 >= 0) & (d4 <= d3),
            (vc <= 0) & (d1 >= 0) & (d3 <= 0),
            (d6 >= 0) & (d5 <= d6),
            (vb <= 0) & (d2 >= 0) & (d6 <= 0),
            (va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0),
        ],
        [_VERTEX_A, _VERTEX_B, _EDGE_AB, _VERTEX_C, _EDGE_CA, _EDGE_BC],
        default=_FACE,
    )
    # The edge parameters' denominators are the squared edge lengths (d1 - d3 = |ab|^2, ...),
    # zero only on degenerate triangles, which are replaced below.
    zeros = np.zeros(len(points))
    t_ab = np.divide(d1, d1 - d3, out=zeros.copy(), where=d1 - d3 > 0)
    t_ca = np.divide(d2, d2 - d6, out=zeros.copy(), where=d2 - d6 > 0)
    w_bc = d4 - d3
    t_bc = np.divide(w_bc, w_bc + d5 - d6, out=zeros.copy(), where=w_bc + d5 - d6 > 0)
    # In the face region the closest point is the projection onto the plane, computed from the
    # normal rather than from barycentrics so that its error does not grow on slivers.
    height = np.divide(_dot(ap, n), nn, out=zeros.copy(), where=nn > 0)
    candidates = {
        _FACE: points - height[:, None] * n,
        _VERTEX_A: a,
        _VERTEX_B: b,
        _VERTEX_C: c,
        _EDGE_AB: a + t_ab[:, None] * ab,
        _EDGE_BC: b + t_bc[:, None] * bc,
        _EDGE_CA: a + t_ca[:, None] * ac,
    }
    closest = np.empty_like(points)
    for code, candidate in candidates.items():
        mask = region == code
        closest[mask] = candidate[mask]

    longest2 = np.maximum(np.maximum(_dot(ab, ab), _dot(ac, ac)), _dot(bc, bc))
    degenerate = nn <= (_DEGENERATE_SINE * longest2) ** 2
    if degenerate.any():
        closest[degenerate], region[degenerate] = _closest_on_edges(
            points[degenerate], triangles[degenerate]
        )
    return closest, region


def _closest_on_edges(points: np.ndarray, triangles: np.ndarray):
    """Closest points on the three edges of each triangle, and their region codes."""
    edges = ((0, 1, _VERTEX_A, _VERTEX_B, _EDGE_AB),
             (1, 2, _VERTEX_B, _VERTEX_C, _EDGE_BC),
             (2, 0, _VERTEX_C, _VERTEX_A, _EDGE_CA))
    best = np.full(len(points), np.inf)
    closest = np.empty_like(points)
    region = np.empty(len(points), dtype=np.intp)
    for i, j, start_code, end_code, edge_code in edges:
        point, t = _closest_on_segments(points, triangles[:, i], triangles[:, j])
        distance2 = _dot(points - point, points - point)
        better = distance2 < best
        best[better] = distance2[better]
        closest[better] = point[better]
        region[better] = np.select([t <= 0, t >= 1], [start_code, end_code], edge_code)[better]
    return closest, region


def point_triangle_distance(points, triangles) -> np.ndarray:
    """Exact Euclidean distance ``(P,)`` of each point ``(P, 3)`` to its triangle ``(P, 3, 3)``.

    Ericson's closest point on a triangle, with all seven Voronoi regions (face, three edges,
    three corners). Degenerate triangles (collinear or coincident corners) are handled as the
    union of their edges, a zero-length edge being a point.
    """
    points = _check_points("points", points, "P")
    triangles = np.asarray(triangles, dtype=np.float64)
    if triangles.shape != (len(points), 3, 3):
        raise ValueError(
            f"triangles must be (P,3,3) with P={len(points)}, got {triangles.shape}"
        )
    _check_points("triangles", triangles.reshape(-1, 3), "P*3")
    closest, _ = _closest_on_triangles(points, triangles)
    return np.linalg.norm(points - closest, axis=1)


def _closest_faces(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray):
    """Exact distances ``(S,)`` of ``points`` to the mesh and the id ``(S,)`` of a closest face."""
    squared, face, _ = igl.point_mesh_squared_distance(
        np.ascontiguousarray(points, np.float64), np.ascontiguousarray(vertices, np.float64),
        np.ascontiguousarray(faces, np.int64),
    )
    return np.sqrt(squared), face


def closest_distances(points, vertices, faces) -> np.ndarray:
    """Exact distances ``(S,)`` (float64, metres) of ``points`` ``(S, 3)`` to a triangle mesh.

    ``vertices`` is ``(V, 3)`` and ``faces`` ``(F, 3)`` integer indices; vertices that no face
    uses are ignored. The result is the brute-force minimum over all triangles, found through
    libigl's bounding-box tree instead of at its ``S x F`` cost.
    """
    points = _check_points("points", points, "S")
    vertices = _check_points("vertices", vertices, "V")
    faces = _check_faces("faces", faces, len(vertices), "vertices")
    if len(faces) == 0:
        raise ValueError("the predicted mesh has no faces (faces is empty)")
    if len(points) == 0:
        return np.zeros(0)
    return _closest_faces(points, vertices, faces)[0]


def scan_to_prediction_mm(scan_vertices, mesh_vertices, mesh_faces) -> float:
    """Mean distance (mm) from the scan vertices ``(S, 3)`` to the predicted mesh.

    ``mesh_vertices`` ``(V, 3)`` and ``mesh_faces`` ``(F, 3)`` are the predicted surface (e.g.
    marching cubes of the predicted SDF); all coordinates are in metres.
    """
    scan_vertices = _check_points("scan_vertices", scan_vertices, "S", allow_empty=False)
    mesh_vertices = _check_points("mesh_vertices", mesh_vertices, "V")
    mesh_faces = _check_faces("mesh_faces", mesh_faces, len(mesh_vertices), "mesh_vertices")
    if len(mesh_faces) == 0:
        raise ValueError("the predicted mesh has no faces (mesh_faces is empty)")
    distances, _ = _closest_faces(scan_vertices, mesh_vertices, mesh_faces)
    return float(distances.mean() * 1000.0)


def cube_offsets(key_or_seed, count: int = 10, size: float = 0.05) -> np.ndarray:
    """``count`` offsets ``(count, 3)`` drawn uniformly in the cube ``[-size/2, size/2]^3``.

    ``key_or_seed`` is a non-negative int seed or a JAX PRNG key (typed or raw ``uint32``); the
    draw is a numpy ``Generator`` seeded from it, so the same seed or key gives the same
    offsets.
    """
    if isinstance(key_or_seed, (int, np.integer)):
        seed = int(key_or_seed)
    else:
        key = key_or_seed
        if jax.dtypes.issubdtype(key.dtype, jax.dtypes.prng_key):
            key = jax.random.key_data(key)
        key = np.asarray(key)
        if not np.issubdtype(key.dtype, np.unsignedinteger):
            raise ValueError(f"key_or_seed must be an int seed or a JAX key, got {key.dtype}")
        seed = key.ravel().tolist()
    if count < 1:
        raise ValueError(f"count must be at least 1, got {count}")
    if not size > 0:
        raise ValueError(f"size must be positive, got {size}")
    rng = np.random.default_rng(seed)
    return rng.uniform(-size / 2, size / 2, size=(count, 3))


def inside_fractions(inside: InsideFn | Sequence[InsideFn], centers, offsets) -> np.ndarray:
    """Fraction ``(T, V)`` or ``(V,)`` of ``centers + offsets`` that lie inside a surface.

    ``centers`` is ``(T, V, 3)`` (T frames of V registration vertices) or ``(V, 3)``;
    ``offsets`` is ``(K, 3)`` (:func:`cube_offsets`). ``inside(points (P, 3)) -> bool (P,)``
    tests a surface; for ``(T, V, 3)`` centres it may also be a sequence of T such functions,
    one per frame, as every frame has its own scan and its own prediction.
    """
    centers = np.asarray(centers, dtype=np.float64)
    if centers.ndim not in (2, 3) or centers.shape[-1] != 3:
        raise ValueError(f"centers must be (T,V,3) or (V,3), got {centers.shape}")
    _check_points("centers", centers.reshape(-1, 3), "T*V")
    offsets = _check_points("offsets", offsets, "K", allow_empty=False)
    frames = centers.reshape(-1, *centers.shape[-2:])
    if callable(inside):
        tests = [inside] * len(frames)
    elif centers.ndim == 3 and len(inside) == len(frames):
        tests = list(inside)
    else:
        raise ValueError(
            f"inside must be a function, or one function per frame for (T,V,3) centers; got "
            f"{type(inside).__name__} for centers {centers.shape}"
        )

    num_vertices, num_offsets = frames.shape[1], len(offsets)
    fractions = np.empty(frames.shape[:2])
    for t, (frame, test) in enumerate(zip(frames, tests)):
        samples = (frame[:, None, :] + offsets[None]).reshape(-1, 3)
        flags = np.asarray(test(samples))
        if flags.dtype != np.bool_ or flags.shape != (len(samples),):
            raise ValueError(
                f"inside must return a bool ({len(samples)},) array, "
                f"got {flags.dtype} {flags.shape}"
            )
        fractions[t] = flags.reshape(num_vertices, num_offsets).mean(axis=1)
    return fractions.reshape(centers.shape[:-1])


def _sum_rows(ids: np.ndarray, rows: np.ndarray, count: int) -> np.ndarray:
    """``(count, 3)`` sums of ``rows`` ``(R, 3)`` grouped by ``ids`` ``(R,)``."""
    return np.stack([np.bincount(ids, weights=rows[:, k], minlength=count) for k in range(3)], axis=1)


def _feature_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Pseudo-normals ``(F, 7, 3)`` of each face's features, indexed by region code.

    Bærentzen and Aanæs's angle-weighted pseudo-normals: the face normal on the face, the sum of
    the normals of the faces sharing an edge on that edge, and the incidence-angle-weighted sum
    of the normals of the faces around a vertex on that vertex. Degenerate faces contribute
    nothing (no normal).
    """
    triangles = vertices[faces]
    normals = np.cross(triangles[:, 1] - triangles[:, 0], triangles[:, 2] - triangles[:, 0])
    twice_area = np.linalg.norm(normals, axis=1)
    edges = np.stack([triangles[:, (k + 1) % 3] - triangles[:, k] for k in range(3)], axis=1)
    longest2 = (edges**2).sum(axis=2).max(axis=1)
    valid = twice_area > _DEGENERATE_SINE * longest2
    normals = np.divide(
        normals, twice_area[:, None], out=np.zeros_like(normals), where=valid[:, None]
    )

    # The angle at corner k lies between the edge leaving it and the reversed edge arriving.
    leaving, arriving = edges, -np.roll(edges, 1, axis=1)
    angles = np.arctan2(
        np.linalg.norm(np.cross(leaving, arriving), axis=2), (leaving * arriving).sum(axis=2)
    )
    corner_normals = (angles[:, :, None] * normals[:, None]).reshape(-1, 3)
    vertex_normals = _sum_rows(faces.ravel(), corner_normals, len(vertices))

    # Edge k of a face runs from corner k to corner k + 1: ab, bc, ca.
    face_edges = np.sort(np.stack([faces, np.roll(faces, -1, axis=1)], axis=2), axis=2).astype(np.int64)
    edge_keys = (face_edges[..., 0] * len(vertices) + face_edges[..., 1]).reshape(-1)
    _, edge_ids = np.unique(edge_keys, return_inverse=True)
    edge_normals = _sum_rows(edge_ids, np.repeat(normals, 3, axis=0), edge_ids.max() + 1)

    features = np.empty((len(faces), 7, 3))
    features[:, _FACE] = normals
    features[:, [_VERTEX_A, _VERTEX_B, _VERTEX_C]] = vertex_normals[faces]
    features[:, [_EDGE_AB, _EDGE_BC, _EDGE_CA]] = edge_normals[edge_ids].reshape(-1, 3, 3)
    return features


def scan_inside(scan_vertices, scan_faces, points) -> np.ndarray:
    """Whether each point ``(P, 3)`` is inside an open scan ``(S, 3)``, ``(F, 3)``: bool ``(P,)``.

    Scans have holes, so neither winding numbers nor ray parity apply. A point ``p`` is inside
    when ``(p - c) . n < 0``, ``c`` being its exact closest point on the scan (faces oriented
    outward) and ``n`` the angle-weighted pseudo-normal of the feature holding ``c``: the face
    normal when ``c`` is inside a face, the sum of the adjacent face normals when it is on an
    edge, their incidence-angle-weighted sum when it is on a vertex. With these pseudo-normals
    the sign is provably correct on a closed manifold (Bærentzen and Aanæs, IEEE TVCG 2005),
    whereas the normal of an arbitrary one of the faces sharing the closest edge or vertex can
    have the wrong sign near creases; on an open scan the test is the same near the surface,
    and along a boundary only the faces present contribute. Points on the surface are outside.
    The sign is that of the surface as meshed: where noise folds triangles over (flipped,
    self-intersecting faces), points whose closest point lies on the fold take its side.
    """
    scan_vertices = _check_points("scan_vertices", scan_vertices, "S", allow_empty=False)
    scan_faces = _check_faces("scan_faces", scan_faces, len(scan_vertices), "scan_vertices")
    if len(scan_faces) == 0:
        raise ValueError("the scan has no faces (scan_faces is empty)")
    points = _check_points("points", points, "P")
    if len(points) == 0:
        return np.zeros(0, dtype=bool)
    _, face = _closest_faces(points, scan_vertices, scan_faces)
    closest, region = _closest_on_triangles(points, scan_vertices[scan_faces[face]])
    normal = _feature_normals(scan_vertices, scan_faces)[face, region]
    return _dot(points - closest, normal) < 0


def volume_change_mse(scan_fractions, predicted_fractions, keep) -> float:
    """Mean squared difference of the frame-to-frame changes of inside fractions.

    ``scan_fractions`` and ``predicted_fractions`` are ``(T, V)`` (:func:`inside_fractions` of
    the scans and of the predictions at the registration vertices), ``keep`` is ``(V,)`` bool
    (False on head, hands and feet). With ``d = diff(fractions, axis=0)`` (``(T-1, V)``), the
    result is the mean over frames and kept vertices of ``(d_scan - d_predicted)^2``.
    """
    arrays = {}
    named = (("scan_fractions", scan_fractions), ("predicted_fractions", predicted_fractions))
    for name, value in named:
        value = np.asarray(value, dtype=np.float64)
        if value.ndim != 2:
            raise ValueError(f"{name} must be (T,V), got {value.shape}")
        if value.shape[0] < 2:
            raise ValueError(
                f"{name} needs at least 2 frames to take changes, got {value.shape[0]}"
            )
        nans = int(np.isnan(value).sum())
        if nans:
            raise ValueError(f"{name} holds {nans} NaN values")
        arrays[name] = value
    scan, predicted = arrays["scan_fractions"], arrays["predicted_fractions"]
    if predicted.shape != scan.shape:
        raise ValueError(
            f"predicted_fractions must match scan_fractions {scan.shape}, got {predicted.shape}"
        )
    keep = np.asarray(keep)
    if keep.dtype != np.bool_ or keep.shape != (scan.shape[1],):
        raise ValueError(
            f"keep must be a ({scan.shape[1]},) bool array, got {keep.dtype} {keep.shape}"
        )
    if not keep.any():
        raise ValueError("keep selects no vertex")
    change = np.diff(scan[:, keep], axis=0) - np.diff(predicted[:, keep], axis=0)
    return float(np.mean(change**2))
