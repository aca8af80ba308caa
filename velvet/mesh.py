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
