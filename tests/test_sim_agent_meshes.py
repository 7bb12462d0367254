"""Agent mesh templates (sim/agent_meshes.py) and AgentSet.meshes: every shape stays inside its box and
faces outwards, a car's front is not its back, walkers swing their legs, owners and determinism."""

from __future__ import annotations

import numpy as np
import open3d as o3d
import pytest

from lirafusion.sim.agent_meshes import (
    CAR_BODIES,
    DEVELOPMENT_M,
    AgentTemplate,
    CarBody,
    LimbTable,
    LookSpec,
    RigKind,
    Shape,
    TwoWheeler,
    build_template,
    pedal_limbs,
    walk_limbs,
)
from lirafusion.sim.agents import (
    CLASS_SPECS,
    Agent,
    AgentSet,
    AgentStates,
    Role,
    draw_size,
)
from lirafusion.sim.materials import Material
from lirafusion.sim.mesh import TriMesh
from lirafusion.sim.roads import straight

TOL_M = 0.01  # the brief's tolerance: a template may touch its box, not leave it


def _look(cls: str, wlh, **kw) -> LookSpec:
    spec = CLASS_SPECS[cls]
    return LookSpec(kw.pop("shape", spec.shape), tuple(float(x) for x in wlh), 0.3, spec.material, **kw)


# Every class and variant: (name, class, LookSpec keywords).
VARIANTS = [(f"car-{b.value}", "car", {"car_body": b}) for b in CarBody] + [
    ("truck", "truck", {}), ("bus", "bus", {}), ("trailer", "trailer", {}), ("construction", "construction_vehicle", {}),
    ("bicycle-rider", "bicycle", {"two_wheeler": TwoWheeler.BICYCLE}),
    ("bicycle-pedalling", "bicycle", {"two_wheeler": TwoWheeler.BICYCLE, "pedalling": True}),
    ("bicycle-parked", "bicycle", {"two_wheeler": TwoWheeler.BICYCLE, "shape": Shape.CYCLE}),
    ("motorcycle-rider", "motorcycle", {"two_wheeler": TwoWheeler.MOTORCYCLE}),
    ("motorcycle-parked", "motorcycle", {"two_wheeler": TwoWheeler.MOTORCYCLE, "shape": Shape.CYCLE}),
    ("pedestrian-walking", "pedestrian", {"walking_speed": 1.4}),
    ("pedestrian-fast", "pedestrian", {"walking_speed": 1.8, "hi_vis": True}),
    ("pedestrian-standing", "pedestrian", {}),
    ("cone", "traffic_cone", {}), ("barrier", "barrier", {})]
# Triangle budgets: ~100 agents rebuilt every 50 ms sweep.
BUDGET = {"car": 330, "pedestrian": 130, "traffic_cone": 100, "barrier": 24}


def _sizes(cls: str, rng: np.random.Generator) -> list[np.ndarray]:
    """The class mean, random draws, and the extremes draw_size allows (40 % of the mean, +3 sigma)."""
    spec = CLASS_SPECS[cls]
    mean = np.array(spec.mean_wlh)
    return [mean, *(draw_size(spec, rng) for _ in range(4)), 0.45 * mean, mean * (1 + 3 * spec.rel_std),
            mean * [1 + 3 * spec.rel_std, 0.5, 1.0]]


def _poses(t: AgentTemplate) -> list[np.ndarray]:
    """The template's vertices, and for articulated ones over a whole gait / crank cycle."""
    v = t.mesh.vertices.astype(np.float64)
    out = [v]
    for f in np.linspace(0.0, 1.0, 24, endpoint=False):
        w = v.copy()
        if t.rig == RigKind.WALK:
            w[t.limb_start:] = walk_limbs(t.walk, np.array([f * t.walk.stride[0]]), np.array([True]))[0]
        elif t.rig == RigKind.PEDAL:
            w[t.limb_start:] = pedal_limbs(t.pedal, np.array([f * DEVELOPMENT_M]))[0]
        else:
            break
        out.append(w)
    return out


@pytest.mark.parametrize("name,cls,kw", VARIANTS, ids=[v[0] for v in VARIANTS])
def test_every_class_and_variant_stays_inside_its_box(name: str, cls: str, kw: dict) -> None:
    rng = np.random.default_rng(3)
    for wlh in _sizes(cls, rng):
        w, l, h = wlh
        t = build_template(_look(cls, wlh, **kw), rng)
        assert len(t.mesh) <= BUDGET.get(cls, 320), f"{name}: {len(t.mesh)} triangles"
        assert np.all(np.isfinite(t.mesh.vertices))
        for v in _poses(t):
            assert np.all(np.abs(v[:, 0]) <= l / 2 + TOL_M), f"{name} {wlh}: x {np.abs(v[:, 0]).max():.3f} > {l / 2:.3f}"
            assert np.all(np.abs(v[:, 1]) <= w / 2 + TOL_M), f"{name} {wlh}: y {np.abs(v[:, 1]).max():.3f} > {w / 2:.3f}"
            assert v[:, 2].min() >= -TOL_M and v[:, 2].max() <= h + TOL_M, f"{name} {wlh}: z {v[:, 2].min():.3f}..{v[:, 2].max():.3f}"


def _scene(mesh: TriMesh) -> o3d.t.geometry.RaycastingScene:
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(mesh.vertices), o3d.core.Tensor(mesh.triangles.astype(np.uint32)))
    return scene


def _cast(scene: o3d.t.geometry.RaycastingScene, origins: np.ndarray, dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    rays = o3d.core.Tensor(np.concatenate([origins, dirs], axis=1).astype(np.float32))
    ans = scene.cast_rays(rays)
    return ans["t_hit"].numpy(), ans["primitive_ids"].numpy().astype(np.int64)


@pytest.mark.parametrize("name,cls,kw", VARIANTS, ids=[v[0] for v in VARIANTS])
def test_visible_faces_point_outwards(name: str, cls: str, kw: dict) -> None:
    """Rays from all around at random points inside the box: the first surface each one meets faces it
    (right-hand normals outwards). Embree hits back faces too, so this only matters for the incidence
    cosine, which the mesh caster takes as |cos| anyway."""
    rng = np.random.default_rng(5)
    wlh = np.array(CLASS_SPECS[cls].mean_wlh)
    t = build_template(_look(cls, wlh, **kw), rng)
    w, l, h = wlh
    n = 6000
    target = rng.uniform([-l / 2, -w / 2, 0.0], [l / 2, w / 2, h], (n, 3))
    d = rng.normal(size=(n, 3))  # from every direction, below included
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    origin = target - d * (np.linalg.norm(wlh) + 2.0)
    hit_t, prim = _cast(_scene(t.mesh), origin, d)
    hit = np.isfinite(hit_t)
    assert hit.mean() > 0.1
    facing = np.einsum("ij,ij->i", t.mesh.face_normals()[prim[hit]], d[hit])
    back = facing >= 0
    # Closed parts never show a back face; a decal (plate, reflector, stripe, window pane: single quads
    # 2 mm off their panel) only through that gap at grazing angles.
    decal = np.isin(t.mesh.material[prim[hit]], [Material.RETROREFLECTOR, Material.GLASS])
    assert np.all(decal[back]) and back.mean() < 1e-3, f"{name}: {back.sum()} of {hit.sum()} first hits are back faces"


def _top_profile(mesh: TriMesh, l: float, h: float, y: float, n: int = 81) -> tuple[np.ndarray, np.ndarray]:
    x = np.linspace(-0.48 * l, 0.48 * l, n)
    o = np.stack([x, np.full(n, y), np.full(n, h + 1.0)], axis=1)
    t, _ = _cast(_scene(mesh), o, np.tile([0.0, 0.0, -1.0], (n, 1)))
    return x, np.where(np.isfinite(t), h + 1.0 - t, 0.0)


@pytest.mark.parametrize("body", list(CarBody), ids=[b.value for b in CarBody])
def test_a_cars_front_is_not_its_back(body: CarBody) -> None:
    """Downward rays along the car's length (the top surface) and level rays from in front and from
    behind: a low hood in front of a taller cabin, and profiles that are not mirror images."""
    p = CAR_BODIES[body]
    l, h = p.typical_lh
    w = 1.9
    t = build_template(_look("car", (w, l, h), car_body=body), np.random.default_rng(1))
    for y in (0.0, 0.25 * w):
        x, z = _top_profile(t.mesh, l, h, y)
        front = z[x > 0.3 * l]
        assert front.max() < 0.75 * h, f"{body}: hood up to {front.max() / h:.2f} h"
        assert z[np.abs(x) < 0.1 * l].max() > 0.9 * h  # the cabin is the tallest part
        mirror = np.abs(z - z[::-1])
        assert mirror.mean() > 0.05 * h, f"{body}: front and back profiles nearly mirror images"
    # Level rays at several heights from 1 m in front and behind: how deep into the box each first hits.
    zs = np.linspace(0.25 * h, 0.95 * h, 15)
    sc = _scene(t.mesh)
    o_front = np.stack([np.full(15, l / 2 + 1.0), np.zeros(15), zs], axis=1)
    tf, _ = _cast(sc, o_front, np.tile([-1.0, 0.0, 0.0], (15, 1)))
    tb, _ = _cast(sc, o_front * [-1, 1, 1], np.tile([1.0, 0.0, 0.0], (15, 1)))
    depth_f, depth_b = np.minimum(tf, l + 2) - 1.0, np.minimum(tb, l + 2) - 1.0
    assert np.abs(depth_f - depth_b).max() > 0.3, f"{body}: front {depth_f.round(2)} vs back {depth_b.round(2)}"
    # Above the hood the windshield stands further back than the rear glass from the tail, except on a
    # pickup, whose cab stands behind an open bed.
    above_hood = zs > max(p.cowl[1], p.tail_z) * h + 0.05
    deeper_in_front = depth_f[above_hood].mean() > depth_b[above_hood].mean()
    assert deeper_in_front == (body != CarBody.PICKUP), f"{body}: front {depth_f.round(2)} vs back {depth_b.round(2)}"


@pytest.mark.parametrize("body", list(CarBody), ids=[b.value for b in CarBody])
def test_plates_and_rear_reflectors_are_retroreflective(body: CarBody) -> None:
    l, h = CAR_BODIES[body].typical_lh
    t = build_template(_look("car", (1.9, l, h), car_body=body), np.random.default_rng(2))
    sc = _scene(t.mesh)
    yz = np.stack(np.meshgrid(np.linspace(-0.95, 0.95, 77), np.linspace(0.05, 0.7 * h, 60)), axis=-1).reshape(-1, 2)
    for sign in (1.0, -1.0):
        o = np.c_[np.full(len(yz), sign * (l / 2 + 1.0)), yz]
        tt, prim = _cast(sc, o, np.tile([-sign, 0.0, 0.0], (len(yz), 1)))
        mats = t.mesh.material[prim[np.isfinite(tt)]]
        retro = np.sum(mats == Material.RETROREFLECTOR)
        assert retro > (10 if sign > 0 else 20), f"{body}: {retro} retroreflector hits from {'front' if sign > 0 else 'back'}"
    assert np.any(t.mesh.material == Material.GLASS) and np.any(t.mesh.material == Material.TIRE)


def _walkers_and_car() -> list[Agent]:
    path = straight(np.array([0.0, 0.0]), 0.0, 40.0)
    short = straight(np.array([0.0, 10.0]), np.pi / 2, 15.0)
    return [Agent(0, "pedestrian", "human.pedestrian.adult", np.array([0.66, 0.73, 1.76]), Role.PEDESTRIAN, path, 1.0,
                  1.4),
            Agent(1, "pedestrian", "human.pedestrian.adult", np.array([0.6, 0.7, 1.7]), Role.PEDESTRIAN, None, 0.0, 0.0,
                  pose=(5.0, 3.0, 0.4), z_base=0.15),
            Agent(2, "car", "vehicle.car", np.array([1.9, 4.6, 1.6]), Role.VEHICLE, short, 2.5, 8.0),
            Agent(3, "bicycle", "vehicle.bicycle", np.array([0.6, 1.7, 1.6]), Role.CYCLE, path, 10.0, 5.0),
            Agent(4, "traffic_cone", "movable_object.trafficcone", np.array([0.4, 0.4, 0.9]), Role.STATIC_OBJECT, None,
                  0.0, 0.0, pose=(-3.0, -2.0, 0.0))]


def _local(mesh: TriMesh, st: AgentStates, i: int) -> np.ndarray:
    """Agent i's vertices (in mesh order) back in its own frame."""
    v = mesh.vertices[np.unique(mesh.triangles[mesh.owner == i])].astype(np.float64)
    c, s = np.cos(st.yaw[i]), np.sin(st.yaw[i])
    d = v - [st.xy[i, 0], st.xy[i, 1], st.z_base[i]]
    return np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], d[:, 2]], axis=1)


def test_walkers_swing_their_legs_standing_pedestrians_do_not() -> None:
    agents = AgentSet(_walkers_and_car())
    assert agents.templates[0].rig == RigKind.WALK and agents.templates[1].rig is None
    assert agents.templates[3].rig == RigKind.PEDAL
    t0, t1 = 2.0, 2.15  # three 20 Hz sweeps apart
    st0, st1 = agents.states(t0), agents.states(t1)
    m0, m1 = agents.meshes(st0), agents.meshes(st1)
    w0, w1 = _local(m0, st0, 0), _local(m1, st1, 0)
    legs = w0[:, 2] < 0.5 * 1.76
    assert np.abs(w1 - w0)[legs].max() > 0.05  # the legs moved relative to the walker
    assert np.abs(w1 - w0)[w0[:, 2] > 0.86 * 1.76].max() < 1e-4  # the head did not
    assert np.abs(_local(m1, st1, 1) - _local(m0, st0, 1)).max() < 1e-4  # the standing one stands still
    assert np.abs(_local(m1, st1, 3) - _local(m0, st0, 3)).max() > 0.03  # the cyclist pedals
    # Whole gait cycles later (same phase) the walker's pose repeats.
    stride = agents.templates[0].walk.stride[0]
    st2 = agents.states(t0 + stride / 1.4)
    assert np.abs(_local(agents.meshes(st2), st2, 0) - w0).max() < 1e-3
    for t in np.linspace(0.0, 6.0, 25):  # inside its box all along the way
        st = agents.states(float(t))
        v = _local(agents.meshes(st), st, 0)
        assert np.all(np.abs(v[:, 0]) <= 0.73 / 2 + TOL_M) and np.all(np.abs(v[:, 1]) <= 0.66 / 2 + TOL_M)


def test_meshes_owners_are_agent_indices_and_inactive_agents_are_left_out() -> None:
    agents = AgentSet(_walkers_and_car())
    st = agents.states(0.5)
    assert st.active.all()
    m = agents.meshes(st)
    assert set(np.unique(m.owner)) == set(range(5))
    assert len(m) == sum(len(t.mesh) for t in agents.templates)
    # Rigid agents are exactly their templates, posed.
    for i in (1, 2, 4):
        ref = agents.templates[i].mesh.posed(st.xy[i, 0], st.xy[i, 1], st.z_base[i], st.yaw[i])
        sel = m.owner == i
        assert np.allclose(m.vertices[m.triangles[sel]], ref.vertices[ref.triangles], atol=1e-4)
        assert np.array_equal(m.material[sel], ref.material)
    # The car leaves at the end of its 15 m path (12.5 m ahead at 8 m/s: gone after ~1.6 s).
    st = agents.states(3.0)
    assert not st.active[2] and st.active[[0, 1, 3, 4]].all()
    m = agents.meshes(st)
    assert 2 not in set(np.unique(m.owner)) and set(np.unique(m.owner)) == {0, 1, 3, 4}
    assert len(m) == sum(len(agents.templates[i].mesh) for i in (0, 1, 3, 4))
    assert m.triangles.max() == len(m.vertices) - 1 and len(np.unique(m.triangles)) == len(m.vertices)
    i = 4
    ref = agents.templates[i].mesh.posed(st.xy[i, 0], st.xy[i, 1], st.z_base[i], st.yaw[i])
    assert np.allclose(m.vertices[m.triangles[m.owner == i]], ref.vertices[ref.triangles], atol=1e-4)
    # No states' travelled (None): everyone at phase 0, still a valid mesh.
    st.travelled = None
    assert len(agents.meshes(st)) == len(m)
    assert len(AgentSet([]).meshes(AgentSet([]).states(0.0))) == 0


def test_meshes_vertex_blocks_give_the_cylinders_the_triangles_give() -> None:
    """AgentSet.meshes hands owner_cylinders its vertex blocks (issue 25): every template vertex is used, so
    the cylinders equal, bit for bit, those derived from the triangles, with agents left out or not."""
    import dataclasses

    agents = AgentSet(_walkers_and_car())
    for t, off in ((0.5, ()), (3.0, ()), (0.5, (1, 3))):
        st = agents.states(t)
        st.active[list(off)] = False
        m = agents.meshes(st)
        assert m.vertex_blocks is not None
        derived = dataclasses.replace(m, vertex_blocks=None).owner_cylinders()
        for a, b in zip(m.owner_cylinders(), derived):
            assert a.dtype == b.dtype and np.array_equal(a, b)
        assert set(m.owner_cylinders()[0]) == set(np.flatnonzero(st.active))


def test_meshes_are_deterministic_per_agent() -> None:
    a, b = AgentSet(_walkers_and_car()), AgentSet(_walkers_and_car())
    st_a, st_b = a.states(1.3), b.states(1.3)
    ma, mb = a.meshes(st_a), b.meshes(st_b)
    for f in ("vertices", "triangles", "material", "reflectance", "owner"):
        assert np.array_equal(getattr(ma, f), getattr(mb, f)), f
    # An agent's template depends on the agent alone, not on which others were built before it.
    rev = AgentSet(_walkers_and_car()[::-1])
    for i in range(5):
        assert np.array_equal(rev.templates[4 - i].mesh.vertices, a.templates[i].mesh.vertices)
    # Car bodies vary between agents (a scene is not one car copied).
    cars = [Agent(k, "car", "vehicle.car", draw_size(CLASS_SPECS["car"], np.random.default_rng(k)), Role.PARKED,
                  None, 0.0, 0.0, pose=(4.0 * k, 0.0, 0.0)) for k in range(40)]
    bodies = {t.body for t in AgentSet(cars).templates}
    assert len(bodies) >= 3


def test_limb_tables_follow_the_exact_gait_and_cranks() -> None:
    """AgentSet poses limbs from one-cycle tables (LimbTable): within ~2 mm of the kinematics."""
    rng = np.random.default_rng(8)
    walker = build_template(_look("pedestrian", (0.66, 0.73, 1.76), walking_speed=1.8), rng)
    rider = build_template(_look("bicycle", (0.6, 1.7, 1.6), two_wheeler=TwoWheeler.BICYCLE, pedalling=True), rng)
    walk, pedal = LimbTable.walkers(walker.walk), LimbTable.pedallers(rider.pedal)
    d = rng.uniform(0.0, 30.0, 200)
    for x in d:
        moving = np.array([x > 3.0])
        exact = walk_limbs(walker.walk, np.array([x]), moving)
        assert np.abs(walk.pose(np.array([x]), moving) - exact).max() < 2e-3
        assert np.abs(pedal.pose(np.array([x]), moving) - pedal_limbs(rider.pedal, np.array([x]))).max() < 2e-3
    # Not moving: the walker stands (its template pose), a cyclist's cranks stay where they are.
    still = walk.pose(np.array([7.3]), np.array([False]))[0]
    assert np.allclose(still, walker.mesh.vertices[walker.limb_start:], atol=1e-5)
