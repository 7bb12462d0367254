"""Street clutter (sim/clutter.py) and its placement in the world (sim/world.py): footprints,
porosity, façade structure, nothing on the carriageway or inside anything else, bicycle racks with
parked bicycles, the ground's height, radar scatterers, determinism and the triangle budget."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
from shapely.geometry import MultiPoint, Point, Polygon

from lirafusion.sim import clutter as cl
from lirafusion.sim.clutter import ScattererKind
from lirafusion.sim.materials import Material
from lirafusion.sim.roads import KERB_HEIGHT_M
from lirafusion.sim.scenario import build_scenario, draw_spec
from lirafusion.sim.world import rack_annotations

# Seeds whose scenes cover a curve with a guard rail (1), a straight road with roadside barriers (2)
# and an intersection with parking and bicycle racks (4).
SCENE_SEEDS = (1, 2, 4)
MAX_STATIC_TRIANGLES = 300_000


def _carriageway(world, xy: np.ndarray) -> np.ndarray:
    m = world.ground.lookup(np.asarray(xy, np.float64))
    return (m == Material.ASPHALT) | (m == Material.LANE_PAINT)


@pytest.fixture(scope="module")
def scenes():
    out = {}
    for seed in SCENE_SEEDS:
        rng = np.random.default_rng(seed)
        out[seed] = build_scenario(draw_spec(rng, rain=False), rng)
    return out


def _pieces(seed: int) -> list[tuple[str, cl.Clutter]]:
    rng = np.random.default_rng(seed)
    xy = np.array([50.0, 60.0])
    curve = np.stack([40 + 12 * np.cos(np.linspace(0, 0.8, 12)), 60 + 12 * np.sin(np.linspace(0, 0.8, 12))], axis=1)
    straight = np.array([[40.0, 60.0], [44.0, 61.0], [48.0, 62.0]])
    out = [
        ("tree", cl.tree(rng, xy)), ("verge_tree", cl.tree(rng, xy, verge=True)), ("bush", cl.bush(rng, xy)),
        ("hedge", cl.hedge(rng, curve)), ("bollard", cl.bollard(rng, xy)), ("sign_post", cl.sign_post(rng, xy, 0.7)),
        ("bin", cl.litter_bin(rng, xy, 0.3)), ("bench", cl.bench(rng, xy, 1.1)), ("hydrant", cl.hydrant(rng, xy)),
        ("parking_meter", cl.parking_meter(rng, xy, 2.0)), ("cabinet", cl.utility_cabinet(rng, xy, -0.4)),
        ("bus_shelter", cl.bus_shelter(rng, xy, 0.25)), ("low_wall", cl.low_wall(rng, curve)),
        ("planter", cl.planter(rng, xy, 0.5)),
        ("facade", cl.facade(rng, xy, 0.4, 14.0, 10.0, 16.0, room=1.0, overhang_room=2.5)),
    ]
    for kind in ("rail", "mesh", "picket"):
        out.append((f"fence_{kind}", cl.fence(rng, straight if kind == "mesh" else curve, kind=kind)))
    for layout in ("row", "inline"):
        item, _ = cl.bike_rack(rng, xy, 0.9, 4, layout=layout)
        out.append((f"bike_rack_{layout}", item))
    return out


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_every_clutter_class_stays_inside_its_footprint_and_has_radar_scatterers(seed: int) -> None:
    for name, item in _pieces(seed):
        assert len(item.mesh) > 0, name
        fp = Polygon(item.footprint).buffer(1e-3)
        base = Polygon(item.base).buffer(1e-3)
        assert fp.is_valid and base.area <= fp.area + 1e-6, name
        v = item.mesh.vertices.astype(np.float64)
        outside = [i for i in range(len(v)) if not fp.contains(Point(v[i, 0], v[i, 1]))]
        assert not outside, f"{name}: {len(outside)} vertices outside the footprint, e.g. {v[outside[0]]}"
        z0 = 0.0 if name == "facade" else KERB_HEIGHT_M  # a building's core reaches below the ground
        assert v[:, 2].min() >= z0 - 1e-4, name
        assert item.z_range[1] == pytest.approx(float(v[:, 2].max()), abs=1e-4)
        if name != "facade":  # façades' radar scatterers are the world's (FACADE, CORNER)
            assert len(item.scatterers) > 0, name
            assert fp.buffer(0.05).contains(MultiPoint(item.scatterers[:, :2])), name
        assert np.isfinite(item.mesh.reflectance).all() and (item.mesh.reflectance > 0).all(), name
        assert set(np.unique(item.mesh.material)) <= {int(m) for m in Material}, name


def test_foliage_is_porous_rays_pass_gaps_and_return_from_inside() -> None:
    o3d = pytest.importorskip("open3d")
    for seed in range(3):
        item = cl.tree(np.random.default_rng(seed), np.array([0.0, 0.0]), 0.0)
        m = item.mesh
        leaves = m.vertices[m.triangles[m.material == Material.FOLIAGE]].reshape(-1, 3)
        lo, hi = leaves.min(axis=0), leaves.max(axis=0)
        ys, zs = np.meshgrid(np.linspace(lo[1], hi[1], 50), np.linspace(lo[2], hi[2], 50))
        cy, cz = (lo[1] + hi[1]) / 2, (lo[2] + hi[2]) / 2
        inner = ((ys - cy) / ((hi[1] - lo[1]) / 2)) ** 2 + ((zs - cz) / ((hi[2] - lo[2]) / 2)) ** 2 < 0.7
        o = np.stack([np.full(inner.sum(), lo[0] - 10.0), ys[inner], zs[inner]], axis=1)
        rays = np.concatenate([o, np.tile([1.0, 0.0, 0.0], (len(o), 1))], axis=1).astype(np.float32)
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(o3d.core.Tensor(m.vertices), o3d.core.Tensor(m.triangles.astype(np.uint32)))
        t = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
        hit = np.isfinite(t)
        assert 0.4 < hit.mean() < 0.97, f"crown silhouette blocks {hit.mean():.2f} of the rays"
        depth = t[hit] - 10.0
        assert np.median(depth) > 0.4, "returns come from inside the crown, not from its hull"
    assert int(Material.FOLIAGE) != int(Material.VEGETATION)  # lidar.py's box-crown depth trick keys on VEGETATION


def _facade_local(item: cl.Clutter, front: np.ndarray, yaw: float) -> np.ndarray:
    v = item.mesh.vertices.astype(np.float64)
    d = v[:, :2] - front
    c, s = np.cos(yaw), np.sin(yaw)
    return np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], v[:, 2]], axis=1)


def test_facades_have_recessed_dark_glass_balconies_and_an_occluder_box() -> None:
    front, yaw = np.array([100.0, 50.0]), 0.3
    recesses, balconies = [], 0
    for seed in range(40):
        item = cl.facade(np.random.default_rng(seed), front, yaw, 16.0, 12.0, 18.0, room=1.0, overhang_room=2.0)
        loc = _facade_local(item, front, yaw)
        glass = item.mesh.material == Material.GLASS
        tri_y = loc[item.mesh.triangles, 1]  # (T, 3) depth into the building, street at y < 0
        pane = glass & (np.abs(tri_y - tri_y[:, :1]).max(axis=1) < 1e-3) & (tri_y[:, 0] > 0)  # the core's street face
        assert pane.any()
        recesses.append(float(tri_y[pane, 0].min()))
        assert (item.mesh.reflectance[pane] <= cl.PANE_REFLECTANCE[1] + 1e-6).all()
        wall = item.mesh.material == Material.FACADE
        assert tri_y[wall].min() <= 1e-3  # wall pieces stand in front of the glass
        slab = (item.mesh.material == Material.CONCRETE) & (tri_y.min(axis=1) <= -cl.BALCONY_DEPTH_M[0] + 1e-3)
        balconies += int(slab.any())
        # The radar keeps the whole building as one box.
        assert item.occluders.shape == (1, 9)
        ox, oy = item.occluders[0, :2]
        assert np.hypot(ox - (front[0] - np.sin(yaw) * 6.0), oy - (front[1] + np.cos(yaw) * 6.0)) < 1e-6
    assert min(recesses) >= cl.CURTAIN_RECESS_M[0] - 1e-6 and max(recesses) <= cl.WINDOW_RECESS_M[1] + 1e-6
    assert balconies >= 3


def test_world_clutter_is_off_the_carriageway_and_inside_nothing(scenes) -> None:
    for seed, sc in scenes.items():
        w = sc.world
        v = w.meshes.vertices.astype(np.float64)
        low = v[:, 2] < 5.0  # tree crowns may reach over the road higher up
        assert not (_carriageway(w, v[:, :2]) & low).any(), f"seed {seed}: clutter on the carriageway"
        # No vertex inside a world solid (kerb slabs: clutter stands on their top face).
        s = w.solids
        for b in range(len(s)):
            d = v - s.center[b]
            c, sn = np.cos(s.yaw[b]), np.sin(s.yaw[b])
            loc = np.stack([c * d[:, 0] + sn * d[:, 1], -sn * d[:, 0] + c * d[:, 1], d[:, 2]], axis=1)
            inside = (np.abs(loc) < s.half[b] - 0.01).all(axis=1)
            assert not inside.any(), f"seed {seed}: clutter inside solid {b} ({Material(int(s.material[b])).name})"
        # Standing pieces do not overlap each other.
        bases = [(p.kind, Polygon(p.base).buffer(-0.01)) for p in w.placed]
        for i in range(len(bases)):
            for j in range(i + 1, len(bases)):
                if bases[i][1].intersects(bases[j][1]):
                    pytest.fail(f"seed {seed}: {bases[i][0]} and {bases[j][0]} overlap")
        # Nor do they stand in an agent's box at the start (parked cars, barriers, people, rack bikes).
        st = sc.agents.states(0.0)
        for i in np.flatnonzero(st.active):
            near = np.hypot(v[:, 0] - st.xy[i, 0], v[:, 1] - st.xy[i, 1]) < 4.0
            if not near.any():
                continue
            d = v[near] - st.center[i]
            c, sn = np.cos(st.yaw[i]), np.sin(st.yaw[i])
            lx, ly = c * d[:, 0] + sn * d[:, 1], -sn * d[:, 0] + c * d[:, 1]
            half = st.wlh[i][[1, 0, 2]] / 2 - 0.05
            inside = (np.abs(lx) < half[0]) & (np.abs(ly) < half[1]) & (np.abs(d[:, 2]) < half[2])
            assert not inside.any(), f"seed {seed}: clutter inside agent {i} ({sc.agents.agents[i].cls})"


def test_worlds_hold_the_new_clutter_and_stay_within_the_triangle_budget(scenes) -> None:
    kinds = set()
    for sc in scenes.values():
        w = sc.world
        assert 20_000 < len(w.meshes) < MAX_STATIC_TRIANGLES
        kinds |= {p.kind for p in w.placed}
        assert sum(p.n_triangles for p in w.placed) == len(w.meshes)
        # Façade boxes left the LiDAR's solids for the occluders; no box crowns remain.
        assert not (w.solids.material == Material.FACADE).any()
        assert not (w.solids.material == Material.VEGETATION).any()
        tall = w.occluders.half[:, 2] > 1.5  # buildings (>= 4 m); the rest are low walls
        assert tall.sum() == sum(p.kind == "facade" for p in w.placed)
        assert (w.occluders.material[tall] == Material.FACADE).all()
        assert (w.occluders.half[~tall, 2] * 2 <= cl.WALL_HEIGHT_M[1] + 1e-6).all()
        assert (w.meshes.owner == -1).all()
    assert {"tree", "facade", "hedge", "bollard", "sign_post", "bin", "low_wall"} <= kinds
    assert any(k.startswith("fence_") for k in kinds)


def test_clutter_makes_radar_scatterers_off_the_carriageway(scenes) -> None:
    new = {k for k in ScattererKind if k >= ScattererKind.HEDGE}  # the clutter's kinds
    seen = set()
    for sc in scenes.values():
        s = sc.world.scatterers
        kinds = set(np.unique(s.kind).tolist())
        assert ScattererKind.TRUNK in kinds and ScattererKind.FACADE in kinds
        seen |= kinds & {int(k) for k in new}
        mine = np.isin(s.kind, [int(k) for k in new])
        assert not _carriageway(sc.world, s.xyz[mine, :2]).any()
        assert np.isfinite(s.rcs_dbsm).all()
    assert len(seen) >= 8, f"only {sorted(ScattererKind(k).name for k in seen)}"


def test_racks_hold_parked_bicycles_and_their_annotations_filter_them(scenes) -> None:
    from lirafusion.eval.bike_racks import RackTable, centres_in_racks

    n_racks = n_bikes = 0
    for sc in scenes.values():
        w = sc.world
        st = sc.agents.states(0.0)
        in_rack = np.zeros(len(st.xy), bool)
        for rack in w.bike_racks:
            n_racks += 1
            assert rack.size[0] > 0.5 and rack.size[1] > 1.0 and rack.size[2] >= 1.0
            assert rack.contains(np.c_[rack.slots[:, :2], np.full(len(rack.slots), rack.center[2])]).all()
            assert not _carriageway(w, rack.slots[:, :2]).any()
            in_rack |= rack.contains(st.center)
        for i in np.flatnonzero(in_rack):
            a = sc.agents.agents[i]
            assert a.cls == "bicycle" and a.category == "vehicle.bicycle", a.cls
            assert sc.agents.attribute(i, 0.0) == "cycle.without_rider"
        parked_in_racks = [i for i, a in enumerate(sc.agents.agents) if a.cls == "bicycle" and a.pose is not None]
        assert set(parked_in_racks) == set(np.flatnonzero(in_rack).tolist())
        n_bikes += len(parked_in_racks)
        # The annotations a keyframe gets, and the devkit's rack filter on them.
        anns = rack_annotations(w, 10_000)
        assert [a.track_id for a in anns] == list(range(10_000, 10_000 + len(w.bike_racks)))
        for a, rack in zip(anns, w.bike_racks):
            assert a.category == "static_object.bicycle_rack" and a.attribute is None
            assert np.allclose(a.size, rack.size) and np.allclose(a.translation, rack.center)
        if anns:
            table = RackTable(np.zeros(len(anns), np.int64), np.array([a.translation for a in anns]),
                              np.array([a.size for a in anns]), np.array([a.rotation for a in anns]))
            hit = centres_in_racks(np.zeros(len(st.xy), np.int64), st.center, table)
            assert np.array_equal(hit, in_rack)
            far = rack_annotations(w, 0, ego_xy=np.array([-1e4, -1e4]), max_range=70.0)
            assert far == []
    assert n_racks >= 2 and n_bikes >= 3


def test_rack_annotations_count_points_in_the_rack_box() -> None:
    rng = np.random.default_rng(3)
    _, rack = cl.bike_rack(rng, np.array([20.0, 30.0]), 0.6, 5)

    inside = rack.center + np.array([[0.0, 0.0, 0.0], [0.1, -0.1, 0.3]])
    outside = rack.center + np.array([[0.0, 0.0, 5.0]])
    (ann,) = rack_annotations(SimpleNamespace(bike_racks=[rack]), 7, lidar_world=np.concatenate([inside, outside]),
                                 radar_world=inside[:1])
    assert (ann.num_lidar_pts, ann.num_radar_pts, ann.track_id) == (2, 1, 7)


def test_ground_is_crowned_and_sidewalks_are_at_kerb_height(scenes) -> None:
    for sc in scenes.values():
        w = sc.world
        gh = w.ground_height
        road = w.layout.main
        hw = road.carriageway_half_width
        s_mid = w.layout.ego_start_s  # the ego's start, far from the intersection's crossing road
        p, h = road.center.at(np.array([s_mid]))
        nl = np.array([-np.sin(h[0]), np.cos(h[0])])
        lat = np.linspace(0.0, hw - 0.05, 40)
        for side in (1.0, -1.0):
            z = gh.height(p[0] + side * lat[:, None] * nl)
            assert z[-1] < 0.015, "the road edge is at gutter height"
            assert np.all(np.diff(z) <= 1e-3), "the crown falls monotonically to the kerb"
            assert z[0] == pytest.approx(min(cl.CAMBER_SLOPE * hw, cl.CAMBER_CAP_M), abs=0.015)
            # Interior slope: ~2 % where not capped.
            sl = -np.diff(z) / np.diff(lat)
            assert np.median(sl[z[1:] < cl.CAMBER_CAP_M - 0.01]) == pytest.approx(cl.CAMBER_SLOPE, abs=0.005)
            # Beyond the ramp (under the kerb slab, within ~1.7 m of the kerb line) the sidewalk is level.
            walk = gh.height(p[0] + side * np.array([hw + 1.8, hw + road.sidewalk_width - 0.1])[:, None] * nl)
            if not (side == 1.0 and "guard rail" in w.features):
                assert np.allclose(walk, KERB_HEIGHT_M, atol=1e-6)
        assert gh.z.dtype == np.float32 and gh.z.min() >= 0.0 and gh.z.max() <= KERB_HEIGHT_M + 1e-6
        # Anything off the carriageway that is more than the ramp away from it is at kerb height.
        xs, ys = gh.node_xy()
        jj, ii = np.meshgrid(np.arange(0, len(xs), 37), np.arange(0, len(ys), 37))
        xy = np.stack([xs[jj.ravel()], ys[ii.ravel()]], axis=1)
        on = _carriageway(w, xy)
        assert (gh.z[ii.ravel(), jj.ravel()][on] <= cl.CAMBER_CAP_M + 1e-6).all()


def test_world_is_deterministic_per_seed(scenes) -> None:
    from lirafusion.sim.world import build_world

    def world(seed: int):
        return build_world(scenes[4].world.layout, np.random.default_rng(seed))

    a, b, c = world(11), world(11), world(12)
    assert np.array_equal(a.meshes.vertices, b.meshes.vertices)
    assert np.array_equal(a.meshes.reflectance, b.meshes.reflectance)
    assert np.array_equal(a.scatterers.rcs_dbsm, b.scatterers.rcs_dbsm)
    assert np.array_equal(a.ground.material, b.ground.material) and np.array_equal(a.ground_height.z, b.ground_height.z)
    assert [r.center.tolist() for r in a.bike_racks] == [r.center.tolist() for r in b.bike_racks]
    assert len(a.meshes) != len(c.meshes) or not np.array_equal(a.meshes.vertices, c.meshes.vertices)


def test_clutter_gives_lidar_returns_from_the_ego(scenes) -> None:
    o3d = pytest.importorskip("open3d")
    sc = scenes[4]
    w = sc.world
    xy, yaw, _, _ = sc.ego_pose(0.0)
    el = np.radians(np.linspace(-30.67, 10.67, 32))
    az = yaw + 2 * np.pi * np.arange(1084) / 1084
    e, a = np.meshgrid(el, az)
    d = np.stack([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)], axis=-1).reshape(-1, 3)
    o = np.tile([xy[0], xy[1], w.ground_height.height(xy[None])[0] + 1.84], (len(d), 1))
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(w.meshes.vertices), o3d.core.Tensor(w.meshes.triangles.astype(np.uint32)))
    out = scene.cast_rays(o3d.core.Tensor(np.concatenate([o, d], axis=1).astype(np.float32)))
    t, k = out["t_hit"].numpy(), out["primitive_ids"].numpy()
    hit = np.isfinite(t) & (t < 100.0)
    mats = set(np.unique(w.meshes.material[k[hit].astype(np.int64)]).tolist())
    assert hit.sum() > 2000
    assert {int(Material.FACADE), int(Material.FOLIAGE), int(Material.METAL)} <= mats


def test_removing_pieces_keeps_the_world_consistent(scenes) -> None:
    import copy

    from lirafusion.sim.world import remove_clutter

    w = copy.deepcopy(scenes[4].world)
    kinds = [p.kind for p in w.placed]
    drop = np.zeros(len(w.placed), bool)
    drop[::3] = True
    drop[kinds.index("bike_rack")] = True  # a rack goes with its annotation box
    n_racks = len(w.bike_racks)
    kept = [p.kind for p, d in zip(w.placed, drop) if not d]
    remove_clutter(w, drop)
    assert [p.kind for p in w.placed] == kept and len(w.bike_racks) == n_racks - 1
    assert sum(p.n_triangles for p in w.placed) == len(w.meshes)
    assert w.meshes.triangles.max() < len(w.meshes.vertices)
    for p in w.placed:
        fp = Polygon(p.footprint).buffer(0.06)
        v = w.meshes.vertices[w.meshes.triangles[p.tris[0]:p.tris[1]]].reshape(-1, 3)
        assert fp.contains(MultiPoint(v[:, :2])), p.kind
        if p.scat[1] > p.scat[0]:
            assert fp.contains(MultiPoint(w.scatterers.xyz[p.scat[0]:p.scat[1], :2])), p.kind
        if p.rack >= 0:
            assert fp.contains(Point(*w.bike_racks[p.rack].center[:2]))
    assert sorted(p.rack for p in w.placed if p.rack >= 0) == list(range(len(w.bike_racks)))
