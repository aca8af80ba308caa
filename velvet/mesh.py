"""Triangle meshes: one frozen dataclass, thin over numpy; PLY bytes for the database.

Vertices are metres in the mesh's own frame (the object frame for object models); faces index
vertices counter-clockwise seen from outside (outward normals by the right-hand rule).
"""

from __future__ import annotations

import io
from dataclasses import dataclass

import numpy as np

__all__ = ["Mesh"]


@dataclass(frozen=True, eq=False)
class Mesh:
    """A triangle mesh.

    Attributes:
        vertices: (V, 3) float64 positions, metres.
        faces: (F, 3) int64 vertex indices, counter-clockwise from outside.
        vertex_colors: (V, 3) uint8 RGB, or None.
    """

    vertices: np.ndarray
    faces: np.ndarray
    vertex_colors: np.ndarray | None = None

    def __post_init__(self) -> None:
        v = np.ascontiguousarray(self.vertices, dtype=np.float64).reshape(-1, 3)
        f = np.ascontiguousarray(self.faces, dtype=np.int64).reshape(-1, 3)
        if f.size and (f.min() < 0 or f.max() >= len(v)):
            raise ValueError(f"Mesh: faces index vertices 0..{len(v) - 1}, got {f.min()}..{f.max()}")
        object.__setattr__(self, "vertices", v)
        object.__setattr__(self, "faces", f)
        if self.vertex_colors is not None:
            c = np.ascontiguousarray(self.vertex_colors, dtype=np.uint8).reshape(-1, 3)
            if len(c) != len(v):
                raise ValueError(f"Mesh: {len(c)} vertex colours for {len(v)} vertices")
            object.__setattr__(self, "vertex_colors", c)

    @property
    def is_empty(self) -> bool:
        return len(self.faces) == 0

    def bounds(self) -> np.ndarray:
        """(2, 3) axis-aligned min and max corners, metres."""
        return np.stack([self.vertices.min(axis=0), self.vertices.max(axis=0)])

    def diameter(self) -> float:
        """Largest distance (m) between two vertices (the BOP object diameter), via the convex hull."""
        if len(self.vertices) < 2:
            return 0.0
        points = self.vertices
        if len(points) > 4:
            from scipy.spatial import ConvexHull, QhullError

            try:
                points = points[ConvexHull(points).vertices]
            except QhullError:  # flat or degenerate: fall back to all points
                pass
        from scipy.spatial.distance import pdist

        return float(pdist(points).max())

    def face_normals(self) -> np.ndarray:
        """(F, 3) unit normals of the faces (zero for degenerate faces)."""
        a, b, c = (self.vertices[self.faces[:, i]] for i in range(3))
        n = np.cross(b - a, c - a)
        length = np.linalg.norm(n, axis=1, keepdims=True)
        return np.divide(n, length, out=np.zeros_like(n), where=length > 0)

    def area(self) -> float:
        """Surface area, square metres."""
        a, b, c = (self.vertices[self.faces[:, i]] for i in range(3))
        return float(0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1).sum())

    def volume(self) -> float:
        """Signed enclosed volume, cubic metres (positive for closed, outward-wound meshes)."""
        a, b, c = (self.vertices[self.faces[:, i]] for i in range(3))
        return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)

    def transformed(self, T_to_from: np.ndarray) -> "Mesh":
        """The mesh with its vertices mapped by a 4x4 transform."""
        T = np.asarray(T_to_from, dtype=np.float64)
        return Mesh(self.vertices @ T[:3, :3].T + T[:3, 3], self.faces, self.vertex_colors)

    def to_trimesh(self):
        import trimesh

        return trimesh.Trimesh(self.vertices, self.faces, vertex_colors=self.vertex_colors, process=False)

    @classmethod
    def from_trimesh(cls, mesh) -> "Mesh":
        colors = None
        visual = getattr(mesh, "visual", None)
        if visual is not None and getattr(visual, "kind", None) == "vertex":
            colors = np.asarray(visual.vertex_colors)[:, :3]
        return cls(np.asarray(mesh.vertices), np.asarray(mesh.faces), colors)

    def to_ply_bytes(self) -> bytes:
        """Binary little-endian PLY (float64 vertices, so millimetres survive a round trip exactly)."""
        header = ["ply", "format binary_little_endian 1.0", f"element vertex {len(self.vertices)}",
                  "property double x", "property double y", "property double z"]
        vertex_dtype = [("x", "<f8"), ("y", "<f8"), ("z", "<f8")]
        if self.vertex_colors is not None:
            header += ["property uchar red", "property uchar green", "property uchar blue"]
            vertex_dtype += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
        header += [f"element face {len(self.faces)}", "property list uchar int vertex_indices", "end_header"]
        vertices = np.empty(len(self.vertices), dtype=vertex_dtype)
        vertices["x"], vertices["y"], vertices["z"] = self.vertices.T
        if self.vertex_colors is not None:
            vertices["red"], vertices["green"], vertices["blue"] = self.vertex_colors.T
        faces = np.empty(len(self.faces), dtype=[("n", "u1"), ("i", "<i4", (3,))])
        faces["n"] = 3
        faces["i"] = self.faces
        return ("\n".join(header) + "\n").encode("ascii") + vertices.tobytes() + faces.tobytes()

    @classmethod
    def from_ply_bytes(cls, data: bytes) -> "Mesh":
        """Read a PLY (any flavour trimesh reads)."""
        import trimesh

        loaded = trimesh.load(io.BytesIO(data), file_type="ply", process=False)
        return cls.from_trimesh(loaded)

    @classmethod
    def load(cls, path) -> "Mesh":
        """Load a mesh file (PLY, OBJ, GLB/glTF, STL) as one mesh, without merging or reordering vertices."""
        import trimesh

        return cls.from_trimesh(trimesh.load(str(path), force="mesh", process=False))


#: Edge of the cells :func:`self_intersecting_pairs` splits a mesh into, in mean edge lengths: cells of
#: a few hundred triangles keep Open3D's all-pairs test cheap.
SELF_INTERSECTION_CELL_EDGES = 12.0


def self_intersecting_pairs(mesh: Mesh, *, cell_m: float | None = None) -> np.ndarray:
    """(K, 2) sorted index pairs of faces that intersect without sharing a vertex, as Open3D's
    ``TriangleMesh.get_self_intersecting_triangles`` finds them, on meshes of millions of faces.

    Open3D tests all pairs (quadratic: hours on a 1 M-face scene). Two intersecting triangles share the
    points of their intersection, so both overlap (by bounding box) every grid cell holding such a point:
    running Open3D's test on the faces of each cell of a grid (edge ``cell_m``, default
    :data:`SELF_INTERSECTION_CELL_EDGES` mean edge lengths) and pooling the pairs finds every pair once
    the duplicates are dropped.
    """
    import open3d as o3d

    if mesh.is_empty:
        return np.zeros((0, 2), dtype=np.int64)
    tri = mesh.vertices[mesh.faces]  # (F, 3, 3)
    if cell_m is None:
        edges = np.linalg.norm(tri[:, 1] - tri[:, 0], axis=1)
        cell_m = SELF_INTERSECTION_CELL_EDGES * float(np.mean(edges) or 1.0)
    origin = tri.reshape(-1, 3).min(axis=0)
    lo = np.floor((tri.min(axis=1) - origin) / cell_m).astype(np.int64)
    hi = np.floor((tri.max(axis=1) - origin) / cell_m).astype(np.int64)
    dims = hi.max(axis=0) + 1
    # every (cell, face) with the face's box overlapping the cell; boxes span a few cells at most
    cells, owners = [], []
    span = hi - lo
    for dx in range(int(span[:, 0].max()) + 1):
        for dy in range(int(span[:, 1].max()) + 1):
            for dz in range(int(span[:, 2].max()) + 1):
                ok = (span[:, 0] >= dx) & (span[:, 1] >= dy) & (span[:, 2] >= dz)
                c = lo[ok] + [dx, dy, dz]
                cells.append((c[:, 0] * dims[1] + c[:, 1]) * dims[2] + c[:, 2])
                owners.append(np.flatnonzero(ok))
    cells, owners = np.concatenate(cells), np.concatenate(owners)
    order = np.argsort(cells, kind="stable")
    cells, owners = cells[order], owners[order]
    bounds = np.flatnonzero(np.diff(cells)) + 1
    found = []
    for group in np.split(owners, bounds):
        if len(group) < 2:
            continue
        faces = mesh.faces[group]
        used, local = np.unique(faces, return_inverse=True)
        part = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(mesh.vertices[used]),
                                         o3d.utility.Vector3iVector(local.reshape(-1, 3).astype(np.int32)))
        pairs = np.asarray(part.get_self_intersecting_triangles())
        if len(pairs):
            found.append(np.sort(group[pairs], axis=1))
    if not found:
        return np.zeros((0, 2), dtype=np.int64)
    return np.unique(np.concatenate(found), axis=0)
