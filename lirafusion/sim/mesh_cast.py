"""LiDAR ray casting against triangle meshes with Embree (`open3d.t.geometry.RaycastingScene`).

Two scenes: the static world (its boxes as 12 triangles each, plus the clutter and vegetation
meshes) is built once per simulated scene; the agents' meshes are built into a second, small scene
every sweep. Each ray is cast into both and the nearer hit wins; the ground is the plane z = ground_z
(tested analytically, it is not a mesh). Rays carry their own origins, so a sweep can be cast from
the sensor's pose at each column's firing time (rolling shutter, docs/design.md §6 "Motion as the
sensors record it").

Why Embree and not the box caster of raycast.py: vehicles and people are now surfaces with slopes
(hoods, windshields, swinging legs) that upright boxes cannot describe, and Embree casts one
HDL-32E sweep against a few thousand triangles in ~1-3 ms on two threads where the numpy box caster
takes ~5 ms against 200 boxes (benchmarks/bench_simulator.py measures the whole sweep).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d

from lirafusion.sim.materials import REFLECTANCE_TABLE, Material
from lirafusion.sim.mesh import TriMesh

# Owner codes of hits that are no triangle (agent indices are >= 0; raycast.STATIC_OWNER = -1 is
# structure, raycast.EGO_OWNER = -2 the ego's own body).
OWNER_GROUND = -4
OWNER_NONE = -5
GROUND_ITERATIONS = 3
# Over the highest grid node: a bilinear blend of equal nodes can round an ulp above them (~1e-17 m).
HEIGHT_BOUND_MARGIN_M = 1e-6
# Embree's threads: the simulator runs one scene per process (datasets.py), two processes on two cores.
EMBREE_THREADS = 1


@dataclass
class SurfaceHits:
    """The nearest surface per ray: what lidar.Lidar.returns needs, whatever the caster."""

    t: np.ndarray  # (R,) float32 distance along the unit ray; inf where nothing was hit
    material: np.ndarray  # (R,) int16 materials.Material (ground hits: the ground map's material)
    reflectance: np.ndarray  # (R,) float32
    cos_incidence: np.ndarray  # (R,) float32 |cos| between ray and surface normal
    owner: np.ndarray  # (R,) int32 agent index, raycast.STATIC_OWNER, OWNER_GROUND or OWNER_NONE


def _scene(mesh: TriMesh, threads: int = EMBREE_THREADS) -> o3d.t.geometry.RaycastingScene | None:
    if not len(mesh):
        return None
    # `threads` builds the BVH too (Open3D's default, all cores, spun both cores of a two-job run for the
    # agents' scene built every sweep); Embree's builders give the same hierarchy for any thread count.
    scene = o3d.t.geometry.RaycastingScene(nthreads=threads)
    scene.add_triangles(o3d.core.Tensor(mesh.vertices), o3d.core.Tensor(mesh.triangles.astype(np.uint32)))
    return scene


class MeshCaster:
    """Casts rays against a static mesh (built once), a per-call dynamic mesh and the ground plane."""

    def __init__(self, static: TriMesh, ground_z: float = 0.0, threads: int = EMBREE_THREADS, ground_height=None):
        """`ground_height`: a gently varying ground (road crown, ~2 %) on top of the plane z = ground_z, a
        clutter.GroundHeight (its `height_xy` and `z_range` are used) or any `f(xy) -> z`; None: flat."""
        self.static = static
        self.ground_z = float(ground_z)
        self.threads = int(threads)
        self.ground_height = ground_height
        self._static_scene = _scene(static, self.threads)

    def _cast_one(self, scene, rays: np.ndarray, dirs: np.ndarray, t_best: np.ndarray, tri_best: np.ndarray,
                  cos: np.ndarray, from_static: np.ndarray, is_static: bool, subset: np.ndarray | None = None) -> None:
        """Cast `rays` (R, 6), or only rays[subset], into `scene`; keep the nearer hits and their |cos| of
        incidence (the same row-wise product over the same contiguous (k, 3) rows as over all hits at the
        end, so the same bits, without gathering every hit's normal twice). `dirs` is rays[:, 3:], contiguous.
        Rows are gathered with `take` (the same values as fancy indexing, several times faster here)."""
        if scene is None:
            return
        # Each ray is traced on its own (rtcIntersect1): which other rays share the call changes nothing.
        out = scene.cast_rays(o3d.core.Tensor(rays if subset is None else rays.take(subset, axis=0)), nthreads=self.threads)
        t = out["t_hit"].numpy()
        ref = t_best if subset is None else t_best[subset]
        closer = np.flatnonzero(t < ref)
        at = closer if subset is None else subset[closer]
        t_best[at] = t[closer]
        tri_best[at] = out["primitive_ids"].numpy()[closer]
        normals = out["primitive_normals"].numpy().take(closer, axis=0)
        cos[at] = np.abs(np.einsum("ij,ij->i", normals, dirs.take(at, axis=0)))
        from_static[at] = is_static

    def static_clearance(self, points: np.ndarray) -> float:
        """A lower bound of the distance from each of `points` (P, 3) to the static mesh: the distance from
        their centroid (an Embree closest-point query) less their largest distance from it; inf if empty."""
        if self._static_scene is None or not len(points):
            return np.inf
        c = np.asarray(points, np.float64).mean(axis=0)
        spread = float(np.sqrt(((points - c) ** 2).sum(axis=1).max()))
        d = self._static_scene.compute_distance(o3d.core.Tensor(c[None].astype(np.float32)), nthreads=self.threads)
        return float(d.numpy()[0]) - spread

    def cast(self, origins: np.ndarray, dirs: np.ndarray, dynamic: TriMesh, max_range: float,
             ground_material=None, dynamic_rays: np.ndarray | None = None, static_rays: np.ndarray | None = None,
             t_cap: np.ndarray | None = None) -> SurfaceHits:
        """Nearest hit per ray. `origins`, `dirs` (R, 3) world frame, dirs unit. `ground_material(xy)` gives
        the ground's material per hit xy (e.g. world.GroundMap.lookup); default asphalt. `dynamic_rays`:
        the indices of the only rays that can hit `dynamic` (None: any), the others skip its scene;
        `static_rays` likewise for the static scene (the caller knows the others' static hits cannot
        matter). `t_cap` (R,): a surface the caller knows at that distance along each ray (inf: none) and
        takes unless the cast finds one strictly nearer, so the ground is not iterated where it cannot be."""
        origins = np.ascontiguousarray(origins, np.float32).reshape(-1, 3)
        dirs = np.ascontiguousarray(dirs, np.float32).reshape(-1, 3)
        n = len(dirs)
        rays = np.concatenate([origins, dirs], axis=1)
        t_best = np.full(n, np.inf, np.float32)
        tri = np.zeros(n, np.uint32)
        cos = np.zeros(n, np.float32)
        from_static = np.zeros(n, bool)
        self._cast_one(self._static_scene, rays, dirs, t_best, tri, cos, from_static, True, static_rays)
        if dynamic_rays is None or len(dynamic_rays):
            self._cast_one(_scene(dynamic, self.threads), rays, dirs, t_best, tri, cos, from_static, False, dynamic_rays)

        material = np.zeros(n, np.int16)
        refl = np.zeros(n, np.float32)
        owner = np.full(n, OWNER_NONE, np.int32)
        hit = np.isfinite(t_best)
        for mesh, sel in ((self.static, np.flatnonzero(hit & from_static)), (dynamic, np.flatnonzero(hit & ~from_static))):
            if not len(sel):
                continue
            k = tri.take(sel)  # take: the same values as fancy indexing, faster on these 1-D gathers
            material[sel] = mesh.material.take(k)
            refl[sel] = mesh.reflectance.take(k)
            owner[sel] = mesh.owner.take(k)

        # Ground plane: nearer than any triangle and within range. Masks become index arrays once (boolean
        # indexing over every ray costs several times more, for the same elements).
        dz = np.ascontiguousarray(dirs[:, 2])
        down = dz < -1e-6
        with np.errstate(divide="ignore", invalid="ignore"):
            tg = np.where(down, (self.ground_z - origins[:, 2]) / dz, np.inf).astype(np.float32)
        if self.ground_height is not None:
            tg = self._on_height_field(origins, dirs, down, tg, t_best, max_range, t_cap)
        g = np.flatnonzero(down & (tg > 0) & (tg < t_best))
        tg_g = tg[g]
        t_best[g] = tg_g
        owner[g] = OWNER_GROUND
        cos[g] = -dz[g]
        if len(g):
            xy = origins.take(g, axis=0)[:, :2] + tg_g[:, None] * dirs.take(g, axis=0)[:, :2]
            gm = (np.full(len(g), Material.ASPHALT, np.int16) if ground_material is None
                  else np.asarray(ground_material(xy.astype(np.float64)), np.int16))
            material[g] = gm
            refl[g] = REFLECTANCE_TABLE[gm]
        far = np.flatnonzero(t_best > max_range)
        t_best[far] = np.inf
        owner[far] = OWNER_NONE
        return SurfaceHits(t_best, material, refl, cos, owner)

    def _on_height_field(self, origins: np.ndarray, dirs: np.ndarray, down: np.ndarray, tg: np.ndarray,
                         t_best: np.ndarray | None = None, max_range: float = np.inf,
                         t_cap: np.ndarray | None = None) -> np.ndarray:
        """Ray/ground distances over a height field by fixed-point iteration from the flat plane: the ground
        slopes by a few per cent at most, so at the grazing angles here each step shrinks the error ~10x
        and three steps reach the millimetre. Steps (kerbs) are solids in the static mesh, not ground.

        Rays whose ground hit can neither be nearer than their mesh hit `t_best` nor within `max_range`
        are not iterated (their ground distance is inf: the ground cannot be what they return), nor those
        whose ground hit lies beyond `t_cap` (a surface the caller puts in front of it then). Every
        iterate is (ground_z + h - o_z) / d_z with h between the grid's lowest and highest node, and
        rounding is monotonic, so the iterates cannot fall below that bound at the highest node."""
        idx = np.flatnonzero(down & np.isfinite(tg))
        gh = self.ground_height
        height_xy = getattr(gh, "height_xy", None)
        z_range = getattr(gh, "z_range", None)
        out = tg.copy()
        if len(idx) and z_range is not None and t_best is not None:
            o_z, d_z = origins[idx, 2].astype(np.float64), dirs[idx, 2].astype(np.float64)
            t_min = ((self.ground_z + (z_range[1] + HEIGHT_BOUND_MARGIN_M) - o_z) / d_z).astype(np.float32)
            useful = (t_min < t_best[idx]) & (t_min <= max_range)
            if t_cap is not None:
                useful &= t_min <= t_cap[idx]
            out[idx[~useful]] = np.inf
            idx = idx[useful]
        if not len(idx):
            return out
        t = tg[idx].astype(np.float64)
        if height_xy is None:
            o, d = origins[idx].astype(np.float64), dirs[idx].astype(np.float64)
            for _ in range(GROUND_ITERATIONS):
                t = (self.ground_z + gh(o[:, :2] + t[:, None] * d[:, :2]) - o[:, 2]) / d[:, 2]
        else:
            # Coordinates apart and contiguous (the same values and operations as through (k, 3) rows).
            o_rows, d_rows = origins.take(idx, axis=0), dirs.take(idx, axis=0)
            ox, oy, oz = (o_rows[:, a].astype(np.float64) for a in range(3))
            dx, dy, dz = (d_rows[:, a].astype(np.float64) for a in range(3))
            g0 = self.ground_z
            for _ in range(GROUND_ITERATIONS):
                x = t * dx
                x += ox
                y = t * dy
                y += oy
                h = height_xy(x, y)
                h = g0 + h
                h -= oz
                h /= dz
                t = h
        out[idx] = np.where(t > 0, t, np.inf).astype(np.float32)
        return out
