"""Triangle meshes with a material, a reflectance and an owner per triangle: what the LiDAR ray caster
(`sim/mesh_cast.py`, Embree through Open3D) sees of agents and of street clutter.

Agent meshes are built in the agent's own frame (x along the heading, y to the left, z up, z = 0 on
the ground, the annotated box centred on x = y = 0) and posed per sweep; static meshes are built in
the world frame once per scene.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lirafusion.sim.raycast import STATIC_OWNER


@dataclass
class TriMesh:
    vertices: np.ndarray  # (V, 3) float32
    triangles: np.ndarray  # (T, 3) int32 vertex indices
    material: np.ndarray  # (T,) int16, a materials.Material
    reflectance: np.ndarray  # (T,) float32 diffuse reflectance at 905 nm (> 1: retroreflector)
    owner: np.ndarray  # (T,) int32: agent index, or raycast.STATIC_OWNER
    # Optional: the vertices come in one block per owner, given as (owner (K,), block starts (K,), block of
    # each vertex (V,)) by meshes built that way (AgentSet.meshes), so owner_cylinders need not derive it.
    vertex_blocks: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None

    def __post_init__(self) -> None:
        self.vertices = np.ascontiguousarray(self.vertices, np.float32).reshape(-1, 3)
        self.triangles = np.ascontiguousarray(self.triangles, np.int32).reshape(-1, 3)
        t = len(self.triangles)
        self.material = np.broadcast_to(np.asarray(self.material, np.int16), (t,)).copy()
        self.reflectance = np.broadcast_to(np.asarray(self.reflectance, np.float32), (t,)).copy()
        self.owner = np.broadcast_to(np.asarray(self.owner, np.int32), (t,)).copy()
        if t and (self.triangles.min() < 0 or self.triangles.max() >= len(self.vertices)):
            raise ValueError(f"triangle indices outside 0..{len(self.vertices) - 1}")

    def __len__(self) -> int:
        return len(self.triangles)

    @classmethod
    def empty(cls) -> "TriMesh":
        return cls(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0), np.zeros(0), np.zeros(0))

    @classmethod
    def concat(cls, parts: list["TriMesh"]) -> "TriMesh":
        parts = [p for p in parts if len(p)]
        if not parts:
            return cls.empty()
        offsets = np.cumsum([0] + [len(p.vertices) for p in parts[:-1]])
        return cls(np.concatenate([p.vertices for p in parts]),
                   np.concatenate([p.triangles + o for p, o in zip(parts, offsets)]),
                   np.concatenate([p.material for p in parts]), np.concatenate([p.reflectance for p in parts]),
                   np.concatenate([p.owner for p in parts]))

    def with_owner(self, owner: int) -> "TriMesh":
        return TriMesh(self.vertices, self.triangles, self.material, self.reflectance, np.full(len(self), owner))

    def posed(self, x: float, y: float, z: float, yaw: float) -> "TriMesh":
        """The mesh rotated by `yaw` about z and moved to (x, y, z)."""
        c, s = np.cos(yaw), np.sin(yaw)
        v = self.vertices.astype(np.float64)
        out = np.stack([c * v[:, 0] - s * v[:, 1] + x, s * v[:, 0] + c * v[:, 1] + y, v[:, 2] + z], axis=1)
        return TriMesh(out, self.triangles, self.material, self.reflectance, self.owner)

    def face_normals(self) -> np.ndarray:
        """(T, 3) unit normals by the right-hand rule over the vertex order."""
        v = self.vertices[self.triangles].astype(np.float64)
        n = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
        return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        return self.vertices.min(axis=0), self.vertices.max(axis=0)

    def owner_cylinders(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Per owner, an upright cylinder around its triangles' vertices: owner (K,), centre xy (K, 2)
        float64, radius (K,), z range (K, 2). With `vertex_blocks` it is around all of the owner's vertices
        (a vertex no triangle uses can only widen it, which is all a conservative use such as
        lidar.Lidar._rays_reaching needs); otherwise the blocks are derived from the triangles (vertices
        no triangle uses are left out, other meshes are sorted first)."""
        if not len(self):
            return np.zeros(0, np.int32), np.zeros((0, 2)), np.zeros(0), np.zeros((0, 2))
        v = self.vertices
        if self.vertex_blocks is not None:
            owners, starts, block = self.vertex_blocks
        else:
            unused = np.iinfo(np.int64).min
            v_owner = np.full(len(self.vertices), unused, np.int64)
            v_owner[self.triangles.reshape(-1)] = np.repeat(self.owner.astype(np.int64), 3)
            if (v_owner == unused).any():  # vertices no triangle uses cannot be hit
                used = v_owner != unused
                v, v_owner = v[used], v_owner[used]
            if (np.diff(v_owner) < 0).any():
                order = np.argsort(v_owner, kind="stable")
                v, v_owner = v[order], v_owner[order]
            starts = np.flatnonzero(np.r_[True, v_owner[1:] != v_owner[:-1]])
            owners = v_owner[starts]
            block = np.repeat(np.arange(len(starts)), np.diff(np.r_[starts, len(v)]))
        lo = np.minimum.reduceat(v, starts, axis=0).astype(np.float64)
        hi = np.maximum.reduceat(v, starts, axis=0).astype(np.float64)
        center = (lo[:, :2] + hi[:, :2]) / 2
        radius = np.maximum.reduceat(np.hypot(v[:, 0] - center[block, 0], v[:, 1] - center[block, 1]), starts)
        return owners.astype(np.int32), center, radius, np.stack([lo[:, 2], hi[:, 2]], axis=1)


# Unit cube corners and its 12 outward-facing triangles (counter-clockwise seen from outside).
_CUBE_SIGNS = np.array([[-1, -1, -1], [1, -1, -1], [1, 1, -1], [-1, 1, -1],
                        [-1, -1, 1], [1, -1, 1], [1, 1, 1], [-1, 1, 1]], np.float64)
_CUBE_TRIS = np.array([[0, 2, 1], [0, 3, 2], [4, 5, 6], [4, 6, 7], [0, 1, 5], [0, 5, 4],
                       [2, 3, 7], [2, 7, 6], [1, 2, 6], [1, 6, 5], [3, 0, 4], [3, 4, 7]], np.int32)


def boxes_mesh(center: np.ndarray, half: np.ndarray, yaw: np.ndarray, material, reflectance, owner=STATIC_OWNER) -> TriMesh:
    """Upright boxes (yaw only) as one mesh, 12 triangles each; per-box material/reflectance/owner."""
    center = np.asarray(center, np.float64).reshape(-1, 3)
    half = np.asarray(half, np.float64).reshape(-1, 3)
    b = len(center)
    yaw = np.broadcast_to(np.asarray(yaw, np.float64), (b,))
    local = _CUBE_SIGNS[None] * half[:, None, :]
    c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    v = np.stack([c * local[..., 0] - s * local[..., 1], s * local[..., 0] + c * local[..., 1], local[..., 2]], -1)
    v = v + center[:, None, :]
    tris = (_CUBE_TRIS[None] + 8 * np.arange(b)[:, None, None]).reshape(-1, 3)
    per_box = lambda a, dt: np.repeat(np.broadcast_to(np.asarray(a, dt), (b,)), 12)  # noqa: E731
    return TriMesh(v.reshape(-1, 3), tris, per_box(material, np.int16), per_box(reflectance, np.float32),
                   per_box(owner, np.int32))
