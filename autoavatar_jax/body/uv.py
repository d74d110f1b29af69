"""UV space: a chart layout of the body mesh and its rasterisation into texel tables.

A `UVLayout` holds the resolution-free geometry: UV vertices (M,2) in [0,1]^2 (u right, v up,
the OBJ convention), UV triangles (F,3) and, for every UV vertex, the mesh vertex it belongs
to (seams give one mesh vertex several UV copies). `rasterize` turns it, once, into a
`UVRaster` for one resolution S: for each texel the 3 mesh vertices of its triangle and
barycentric weights (`to_uv`), and for each mesh vertex the bilinear taps of all its UV copies
(`from_uv`). Texel (row, col) has its centre at u = (col + 0.5) / S, v = 1 - (row + 0.5) / S.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from autoavatar_jax import files


@dataclasses.dataclass(frozen=True)
class UVLayout:
    """verts_uv (M,2) float in [0,1]; faces_uv (F,3) int into verts_uv; uv_to_vertex (M,) int,
    the mesh vertex of each UV vertex; num_vertices N, the mesh's vertex count."""

    verts_uv: np.ndarray
    faces_uv: np.ndarray
    uv_to_vertex: np.ndarray
    num_vertices: int

    @property
    def mesh_faces(self) -> np.ndarray:
        """(F,3) mesh-vertex indices of each UV triangle."""
        return self.uv_to_vertex[self.faces_uv]

    @property
    def v2uv(self) -> np.ndarray:
        """(N,K) the UV copies of each mesh vertex, padded with -1 (K = most copies of any vertex)."""
        order = np.argsort(self.uv_to_vertex, kind="stable")
        counts = np.bincount(self.uv_to_vertex, minlength=self.num_vertices)
        rank = np.arange(order.size) - np.repeat(np.cumsum(counts) - counts, counts)
        table = np.full((self.num_vertices, max(int(counts.max()), 1)), -1, np.int64)
        table[self.uv_to_vertex[order], rank] = order
        return table


def make_uv_layout(verts_uv, faces_uv, v2uv, *, uv_range=None, source="UV layout") -> UVLayout:
    """Builds a layout from the original implementation's triple.

    verts_uv (M,2); faces_uv (F,3) into verts_uv; v2uv (N,K) listing the UV vertices of each
    mesh vertex, padded with negative numbers. uv_range is "0,1" or "-1,1" (the original code
    stores [-1,1]); None infers it: any negative coordinate means [-1,1].
    """
    verts_uv = np.asarray(verts_uv, np.float64)
    faces_uv = np.asarray(faces_uv, np.int64)
    v2uv = np.asarray(v2uv, np.int64)
    if v2uv.ndim == 1:
        v2uv = v2uv[:, None]
    if verts_uv.ndim != 2 or verts_uv.shape[1] != 2:
        raise ValueError(f"{source}: verts_uv must have shape (M,2), got {verts_uv.shape}")
    if faces_uv.ndim != 2 or faces_uv.shape[1] != 3:
        raise ValueError(f"{source}: faces_uv must have shape (F,3), got {faces_uv.shape}")
    if v2uv.ndim != 2:
        raise ValueError(f"{source}: v2uv must have shape (N,K), got {v2uv.shape}")
    m = verts_uv.shape[0]
    if faces_uv.size and (faces_uv.min() < 0 or faces_uv.max() >= m):
        raise ValueError(f"{source}: faces_uv index UV vertices outside [0, {m})")
    uv_to_vertex = np.full(m, -1, np.int64)
    vertex_ids, _ = np.nonzero(v2uv >= 0)
    uv_ids = v2uv[v2uv >= 0]
    if uv_ids.size and uv_ids.max() >= m:
        raise ValueError(f"{source}: v2uv indexes UV vertices outside [0, {m})")
    uv_to_vertex[uv_ids] = vertex_ids
    if (uv_to_vertex < 0).any():
        missing = int((uv_to_vertex < 0).sum())
        raise ValueError(f"{source}: {missing} UV vertices are not listed in v2uv for any mesh vertex")
    return layout_from_uv_to_vertex(
        verts_uv, faces_uv, uv_to_vertex, v2uv.shape[0], uv_range=uv_range, source=source
    )


def layout_from_uv_to_vertex(
    verts_uv, faces_uv, uv_to_vertex, num_vertices, *, uv_range=None, source="UV layout"
) -> UVLayout:
    """Builds a layout from verts_uv (M,2), faces_uv (F,3) and uv_to_vertex (M,)."""
    verts_uv = np.asarray(verts_uv, np.float64)
    if uv_range is None:
        uv_range = "-1,1" if (verts_uv < 0).any() else "0,1"
    if uv_range == "-1,1":
        verts_uv = (verts_uv + 1.0) / 2.0
    elif uv_range != "0,1":
        raise ValueError(f"{source}: uv_range must be '0,1' or '-1,1', got {uv_range!r}")
    if verts_uv.size and (verts_uv.min() < -1e-6 or verts_uv.max() > 1 + 1e-6):
        raise ValueError(
            f"{source}: UV coordinates must lie in [0,1] (or [-1,1] with uv_range='-1,1'), "
            f"got range [{verts_uv.min():.3f}, {verts_uv.max():.3f}]"
        )
    uv_to_vertex = np.asarray(uv_to_vertex, np.int64)
    covered = np.zeros(num_vertices, bool)
    covered[uv_to_vertex] = True
    if not covered.all():
        raise ValueError(
            f"{source}: {int((~covered).sum())} of {num_vertices} mesh vertices have no UV coordinate"
        )
    return UVLayout(
        verts_uv=np.clip(verts_uv, 0.0, 1.0),
        faces_uv=np.asarray(faces_uv, np.int64),
        uv_to_vertex=uv_to_vertex,
        num_vertices=int(num_vertices),
    )


def load_obj_uv(path) -> tuple[np.ndarray, np.ndarray, UVLayout]:
    """Reads an OBJ with `v`, `vt` and `f v/vt[/vn]` records (polygons are fanned).

    Returns (vertices (N,3), faces (F,3), layout); the layout's mesh faces equal `faces`.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"UV template OBJ not found: {path}")
    positions, uvs, corner_v, corner_vt = [], [], [], []
    with path.open() as f:
        for line_number, line in enumerate(f, 1):
            parts = line.split()
            if not parts:
                continue
            if parts[0] == "v":
                positions.append([float(x) for x in parts[1:4]])
            elif parts[0] == "vt":
                uvs.append([float(x) for x in parts[1:3]])
            elif parts[0] == "f":
                refs = [p.split("/") for p in parts[1:]]
                if any(len(r) < 2 or not r[1] for r in refs):
                    raise ValueError(
                        f"{path}:{line_number}: face record without texture indices (need f v/vt)"
                    )
                v_ids = [int(r[0]) for r in refs]
                vt_ids = [int(r[1]) for r in refs]
                for k in range(1, len(refs) - 1):
                    corner_v.append([v_ids[0], v_ids[k], v_ids[k + 1]])
                    corner_vt.append([vt_ids[0], vt_ids[k], vt_ids[k + 1]])
    if not corner_v:
        raise ValueError(f"{path}: no faces with texture coordinates (f v/vt records)")
    vertices = np.asarray(positions, np.float64)
    uv = np.asarray(uvs, np.float64)
    faces = _resolve_obj_indices(np.asarray(corner_v), len(vertices))
    faces_uv = _resolve_obj_indices(np.asarray(corner_vt), len(uv))
    uv_to_vertex = np.full(len(uv), -1, np.int64)
    uv_to_vertex[faces_uv.reshape(-1)] = faces.reshape(-1)
    conflict = uv_to_vertex[faces_uv.reshape(-1)] != faces.reshape(-1)
    if conflict.any():
        raise ValueError(f"{path}: a texture vertex is shared by different mesh vertices")
    used_uv = uv_to_vertex >= 0
    remap = np.cumsum(used_uv) - 1
    layout = layout_from_uv_to_vertex(
        uv[used_uv], remap[faces_uv], uv_to_vertex[used_uv], len(vertices), source=str(path)
    )
    return vertices, faces, layout


def _resolve_obj_indices(indices, count):
    # OBJ indices are 1-based; negative ones count back from the end.
    return np.where(indices > 0, indices - 1, count + indices).astype(np.int64)


def save_obj_uv(path, vertices, faces, layout: UVLayout) -> None:
    """Writes vertices (N,3), faces (F,3) and the layout's UVs as an OBJ with f v/vt records."""
    if not np.array_equal(layout.mesh_faces, np.asarray(faces)):
        raise ValueError("save_obj_uv: the layout's UV triangles do not match `faces`")
    lines = [f"v {x:.7f} {y:.7f} {z:.7f}" for x, y, z in np.asarray(vertices)]
    lines += [f"vt {u:.8f} {v:.8f}" for u, v in layout.verts_uv]
    lines += [
        f"f {a + 1}/{ta + 1} {b + 1}/{tb + 1} {c + 1}/{tc + 1}"
        for (a, b, c), (ta, tb, tc) in zip(np.asarray(faces), layout.faces_uv)
    ]
    files.write_text(path, "\n".join(lines) + "\n")


def load_uv_layout(path, num_vertices=None, *, uv_range=None) -> UVLayout:
    """Reads a layout from an OBJ (`vt` + `f v/vt`) or an npz with verts_uv, faces_uv, v2uv."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"UV layout file not found: {path}")
    if path.suffix.lower() == ".obj":
        _, _, layout = load_obj_uv(path)
    elif path.suffix.lower() == ".npz":
        data = files.load_npz(path, ("verts_uv", "faces_uv", "v2uv"))
        missing = [k for k in ("verts_uv", "faces_uv", "v2uv") if k not in data]
        if missing:
            raise ValueError(f"{path}: missing arrays {missing} (need verts_uv, faces_uv, v2uv)")
        layout = make_uv_layout(
            data["verts_uv"], data["faces_uv"], data["v2uv"], uv_range=uv_range, source=str(path)
        )
    else:
        raise ValueError(f"{path}: unknown UV layout format {path.suffix!r}; expected .obj or .npz")
    if num_vertices is not None and layout.num_vertices != num_vertices:
        raise ValueError(
            f"{path}: the UV layout covers {layout.num_vertices} mesh vertices, "
            f"the body model has {num_vertices}"
        )
    return layout


def save_uv_layout(path, layout: UVLayout) -> None:
    """Writes the layout as an npz of verts_uv (in [0,1]), faces_uv and v2uv."""
    files.write_npz(path, dict(verts_uv=layout.verts_uv, faces_uv=layout.faces_uv, v2uv=layout.v2uv,
                               uv_range=np.array("0,1")))


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class UVRaster:
    """A layout rasterised at S x S.

    texel_vertices (S,S,3) int32 mesh vertices of the triangle under each texel (0 if empty);
    texel_weights (S,S,3) barycentric weights (all 0 for empty texels);
    sample_texels (N,4K) int32 flat texel indices of the bilinear taps of each vertex's K UV
    copies; sample_weights (N,4K) their weights, already divided by the vertex's copy count.
    """

    texel_vertices: jax.Array
    texel_weights: jax.Array
    sample_texels: jax.Array
    sample_weights: jax.Array
    resolution: int = dataclasses.field(metadata=dict(static=True))

    @property
    def texel_mask(self) -> jax.Array:
        """(S,S) True where a texel carries a triangle."""
        return jnp.sum(self.texel_weights, axis=-1) > 0


def _barycentric(points, a, b, c):
    """points, a, b, c (K,2) -> barycentric coordinates (K,3); degenerate triangles give NaN."""
    v0, v1, v2 = b - a, c - a, points - a
    d00 = np.einsum("ij,ij->i", v0, v0)
    d01 = np.einsum("ij,ij->i", v0, v1)
    d11 = np.einsum("ij,ij->i", v1, v1)
    d20 = np.einsum("ij,ij->i", v2, v0)
    d21 = np.einsum("ij,ij->i", v2, v1)
    denom = d00 * d11 - d01 * d01
    with np.errstate(divide="ignore", invalid="ignore"):
        w1 = (d11 * d20 - d01 * d21) / denom
        w2 = (d00 * d21 - d01 * d20) / denom
    return np.stack([1.0 - w1 - w2, w1, w2], axis=-1)


def _distance_to_triangle(points, a, b, c, bary):
    """Distance (K,) from each point to its triangle (0 inside), all (K,2)."""
    inside = (bary >= 0).all(axis=-1)
    best = np.where(inside, 0.0, np.inf)
    corners = (a, b, c)
    for i in range(3):
        p, q = corners[i], corners[(i + 1) % 3]
        edge = q - p
        length_sq = np.maximum(np.einsum("ij,ij->i", edge, edge), 1e-30)
        t = np.clip(np.einsum("ij,ij->i", points - p, edge) / length_sq, 0.0, 1.0)
        best = np.minimum(best, np.linalg.norm(points - (p + t[:, None] * edge), axis=-1))
    return best


def rasterize(layout: UVLayout, resolution: int, *, dilation: float = 1.5) -> UVRaster:
    """Rasterises the layout at resolution x resolution texels.

    Texels whose centre lies within `dilation` texels of a chart (but outside every triangle)
    take the closest triangle's barycentrics, extrapolated linearly, so bilinear reads at chart
    borders see the chart's own values instead of zeros; 0 disables this.
    """
    s = int(resolution)
    if s < 2:
        raise ValueError(f"rasterize: resolution must be at least 2, got {resolution}")
    tri_uv = layout.verts_uv[layout.faces_uv]
    # Pixel coordinates: x to the right (u), y downwards (1 - v), texel centres at k + 0.5.
    tri_px = np.stack([tri_uv[..., 0] * s, (1.0 - tri_uv[..., 1]) * s], axis=-1)
    lo = np.floor(tri_px.min(axis=1) - 0.5 - dilation).astype(np.int64)
    hi = np.ceil(tri_px.max(axis=1) - 0.5 + dilation).astype(np.int64)
    lo = np.clip(lo, 0, s - 1)
    hi = np.clip(hi, 0, s - 1)
    width = hi[:, 0] - lo[:, 0] + 1
    height = hi[:, 1] - lo[:, 1] + 1
    counts = width * height
    face_ids = np.repeat(np.arange(len(counts)), counts)
    local = np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts)
    xs = lo[face_ids, 0] + local % width[face_ids]
    ys = lo[face_ids, 1] + local // width[face_ids]
    centres = np.stack([xs + 0.5, ys + 0.5], axis=-1)
    a, b, c = (tri_px[face_ids, k] for k in range(3))
    bary = _barycentric(centres, a, b, c)
    valid = np.isfinite(bary).all(axis=-1)
    dist = _distance_to_triangle(centres, a, b, c, np.where(valid[:, None], bary, -1.0))
    keep = valid & (dist <= dilation)
    texel = (ys * s + xs)[keep]
    face_ids, bary, dist = face_ids[keep], bary[keep], dist[keep]
    # Where triangles compete for a texel, the one containing (or closest to) its centre wins;
    # ties go to the triangle with the largest smallest barycentric weight, i.e. the most central.
    order = np.lexsort((-bary.min(axis=-1), dist, texel))
    texel, face_ids, bary = texel[order], face_ids[order], bary[order]
    first = np.ones(texel.size, bool)
    first[1:] = texel[1:] != texel[:-1]
    texel_vertices = np.zeros((s * s, 3), np.int32)
    texel_weights = np.zeros((s * s, 3), np.float32)
    texel_vertices[texel[first]] = layout.mesh_faces[face_ids[first]]
    texel_weights[texel[first]] = bary[first]

    sample_texels, sample_weights = _bilinear_taps(layout, s)
    return UVRaster(
        texel_vertices=jnp.asarray(texel_vertices.reshape(s, s, 3)),
        texel_weights=jnp.asarray(texel_weights.reshape(s, s, 3)),
        sample_texels=jnp.asarray(sample_texels, jnp.int32),
        sample_weights=jnp.asarray(sample_weights, jnp.float32),
        resolution=s,
    )


def _bilinear_taps(layout: UVLayout, s: int):
    """Flat texel indices (N,4K) and weights (N,4K) of bilinear reads at every UV copy."""
    v2uv = layout.v2uv
    valid = v2uv >= 0
    uv = layout.verts_uv[np.where(valid, v2uv, 0)]
    image = np.stack([uv[..., 0], 1.0 - uv[..., 1]], axis=-1)
    return bilinear_taps(image, valid / valid.sum(axis=1, keepdims=True), s)


def bilinear_taps(image, copy_weights, s: int, zero_padded: bool = False):
    """Flat texel indices (N,4K) int64 and weights (N,4K) of bilinear reads of an (s,s) map at
    image (N,K,2) in [0,1] (x along the columns, y down the rows, texel centres at
    (k + 0.5) / s), each of the K reads weighted by copy_weights (N,K). Taps beyond the map
    read its edge texels, or with zero_padded weigh 0 (grid_sample's zero padding)."""
    x = image[..., 0] * s - 0.5
    y = image[..., 1] * s - 0.5
    x0, y0 = np.floor(x), np.floor(y)
    taps, weights = [], []
    for dy, wy in ((0, 1.0 - (y - y0)), (1, y - y0)):
        for dx, wx in ((0, 1.0 - (x - x0)), (1, x - x0)):
            xi, yi = x0 + dx, y0 + dy
            inside = (xi >= 0) & (xi < s) & (yi >= 0) & (yi < s)
            taps.append((np.clip(yi, 0, s - 1) * s + np.clip(xi, 0, s - 1)).astype(np.int64))
            weights.append(np.where(inside, wx * wy, 0.0) if zero_padded else wx * wy)
    n, k = image.shape[:2]
    weights = np.stack(weights, axis=-1) * np.asarray(copy_weights)[..., None]
    return np.stack(taps, axis=-1).reshape(n, 4 * k), weights.reshape(n, 4 * k)


def to_uv(raster: UVRaster, features):
    """Vertex features (...,N,C) -> UV map (...,S,S,C) by barycentric interpolation; empty
    texels are zero."""
    gathered = jnp.take(features, raster.texel_vertices, axis=-2)
    return jnp.einsum("...ijkc,ijk->...ijc", gathered, raster.texel_weights)


def from_uv(raster: UVRaster, uv_map):
    """UV map (...,S,S,C) -> vertex features (...,N,C): bilinear reads at every UV copy of a
    vertex, averaged over the copies."""
    s = raster.resolution
    flat = uv_map.reshape(uv_map.shape[:-3] + (s * s, uv_map.shape[-1]))
    taps = jnp.take(flat, raster.sample_texels, axis=-2)
    return jnp.einsum("...nkc,nk->...nc", taps, raster.sample_weights)


def uv_coverage(raster: UVRaster, num_vertices: int) -> dict:
    """How much of the mesh the raster represents: the fraction of texels carrying a triangle
    and the fraction of mesh vertices with non-zero weight in at least one texel."""
    weights = np.asarray(raster.texel_weights).reshape(-1, 3)
    vertices = np.asarray(raster.texel_vertices).reshape(-1, 3)
    seen = np.zeros(num_vertices, bool)
    seen[vertices[weights > 1e-6]] = True
    return {
        "texel_fraction": float((weights.sum(axis=1) > 0).mean()),
        "vertex_fraction": float(seen.mean()),
    }
