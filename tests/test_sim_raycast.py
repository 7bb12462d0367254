"""The culled grid ray caster against brute force (every ray against every box), and segment occlusion."""

from __future__ import annotations

import numpy as np

from lirafusion.data.calibration import standard_mounts
from lirafusion.geometry import transform_matrix
from lirafusion.sim.raycast import HIT_GROUND, HIT_NONE, RayGrid, Solids, _slab, _to_local, cast_grid, segments_blocked


def _random_world(rng: np.random.Generator, n: int, origin: np.ndarray) -> Solids:
    c = np.c_[origin[0] + rng.uniform(-60, 60, n), origin[1] + rng.uniform(-60, 60, n), np.zeros(n)]
    half = np.c_[rng.uniform(0.1, 6.0, n), rng.uniform(0.1, 3.0, n), rng.uniform(0.2, 6.0, n)]
    c[:, 2] = half[:, 2] + rng.uniform(0.0, 3.0, n) * (rng.random(n) < 0.3)  # some float (crowns, signs)
    far = np.hypot(c[:, 0] - origin[0], c[:, 1] - origin[1]) > np.hypot(half[:, 0], half[:, 1]) + 1.0
    c, half = c[far], half[far]
    m = len(c)
    return Solids(c, half, rng.uniform(-np.pi, np.pi, m), np.full(m, 0.3, np.float32), np.zeros(m, np.int16),
                  np.arange(m, dtype=np.int32))


def _brute_force(origin: np.ndarray, dirs: np.ndarray, solids: Solids, max_range: float) -> tuple[np.ndarray, np.ndarray]:
    n = len(dirs)
    t_best = np.full(n, np.inf)
    who = np.full(n, HIT_NONE)
    down = dirs[:, 2] < -1e-6
    tg = np.where(down, -origin[2] / np.where(down, dirs[:, 2], -1), np.inf)
    ok = down & (tg <= max_range)
    t_best[ok], who[ok] = tg[ok], HIT_GROUND
    for b in range(len(solids)):
        idx = np.full(n, b)
        o = _to_local(np.broadcast_to(origin, (n, 3)).copy(), solids, idx)
        c, s = np.cos(solids.yaw[b]), np.sin(solids.yaw[b])
        d = np.stack([c * dirs[:, 0] + s * dirs[:, 1], -s * dirs[:, 0] + c * dirs[:, 1], dirs[:, 2]], axis=1)
        tn, tf, _ = _slab(o, d, np.broadcast_to(solids.half[b], (n, 3)))
        hit = (tn <= tf) & (tn > 0) & (tn < t_best)
        t_best[hit], who[hit] = tn[hit], b
    return t_best, who


def test_culled_grid_cast_matches_brute_force() -> None:
    rng = np.random.default_rng(0)
    m = standard_mounts()["LIDAR_TOP"].mount
    grid = RayGrid(np.radians(np.linspace(-30.67, 10.67, 32)), 1084)
    dirs_s = grid.directions()
    for trial in range(2):
        origin_xy = np.array([200.0, 200.0])
        yaw = rng.uniform(-np.pi, np.pi)
        s2w = transform_matrix([*origin_xy, 0.0], [np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)]) @ transform_matrix(
            m.translation, m.rotation)
        solids = _random_world(rng, 80, origin_xy)
        hits = cast_grid(s2w[:3, 3], s2w[:3, :3], grid, dirs_s, solids, 100.0)
        dirs_w = (dirs_s @ s2w[:3, :3].T.astype(np.float32)).astype(np.float64)
        t_ref, who_ref = _brute_force(s2w[:3, 3], dirs_w, solids, 100.0)
        same = hits.solid == who_ref
        # float32 vs float64 may flip rays that graze an edge or tie between two boxes: a handful at most.
        assert same.mean() > 0.999, (trial, (~same).sum())
        both = same & np.isfinite(t_ref)
        assert np.abs(hits.t[both] - t_ref[both]).max() < 1e-3


def test_segments_blocked_sees_walls_and_skips_the_target_itself() -> None:
    origin = np.array([0.0, 0.0, 1.8])
    # A wall at x = 10 (y -3..1, z 0..4) and a car-sized box owned by agent 7 behind it.
    wall = Solids(np.array([[10.0, -1.0, 2.0], [30.0, 5.0, 1.0]]), np.array([[0.2, 2.0, 2.0], [2.0, 1.0, 1.0]]),
                  np.zeros(2), np.zeros(2, np.float32), np.zeros(2, np.int16), np.array([-1, 7], np.int32))
    ends = np.array([[20.0, 0.0, 1.0], [20.0, 10.0, 1.0], [5.0, 0.0, 1.0], [28.0, 5.0, 1.0], [40.0, 0.0, 12.0]])
    blocked = segments_blocked(origin, ends, wall, skip_owner=np.array([-9, -9, -9, 7, -9], np.int32))
    assert blocked.tolist() == [0, -1, -1, -1, -1]  # behind the wall / beside it / before it / own box / over it


def _segments_blocked_dense(origin, end, solids: Solids, skip_owner, shrink: float = 0.05) -> np.ndarray:
    """segments_blocked as it was before issue 25: every (segment, solid) pair in one dense table."""
    vec = end - origin
    length = np.linalg.norm(vec, axis=1)
    unit = vec / np.maximum(length, 1e-9)[:, None]
    t_stop = np.maximum(length - shrink, 0.0)
    seg_az, seg_r = np.arctan2(vec[:, 1], vec[:, 0]), np.hypot(vec[:, 0], vec[:, 1])
    out = np.full(len(end), -1, np.int32)
    reach = np.hypot(solids.center[:, 0] - origin[0], solids.center[:, 1] - origin[1]) - np.hypot(solids.half[:, 0], solids.half[:, 1])
    keep = np.flatnonzero(reach < seg_r.max())
    solids = solids.select(keep)
    corners = solids.corners()[:, :4, :2] - origin[:2]
    az_c = np.arctan2(solids.center[:, 1] - origin[1], solids.center[:, 0] - origin[0])
    daz = (np.arctan2(corners[..., 1], corners[..., 0]) - az_c[:, None] + np.pi) % (2 * np.pi) - np.pi
    lo, hi = daz.min(axis=1) - 1e-3, daz.max(axis=1) + 1e-3
    q = _to_local(np.broadcast_to(origin, (len(solids), 3)).copy(), solids, np.arange(len(solids)))
    d_min = np.hypot(np.maximum(np.abs(q[:, 0]) - solids.half[:, 0], 0.0), np.maximum(np.abs(q[:, 1]) - solids.half[:, 1], 0.0))
    rel = (seg_az[:, None] - az_c[None, :] + np.pi) % (2 * np.pi) - np.pi
    cand = ((rel >= lo[None]) & (rel <= hi[None])) | (d_min < 1e-6)[None]
    cand &= (d_min[None] < seg_r[:, None]) & (solids.owner[None, :] != skip_owner[:, None])
    si, bi = np.nonzero(cand)
    c, s = np.cos(solids.yaw[bi]), np.sin(solids.yaw[bi])
    u = unit[si]
    d_loc = np.stack([c * u[:, 0] + s * u[:, 1], -s * u[:, 0] + c * u[:, 1], u[:, 2]], axis=1)
    t_near, t_far, _ = _slab(q[bi], d_loc, solids.half[bi])
    hit = (t_near <= t_far) & (t_far > 0) & (t_near < t_stop[si])
    out[si[hit]] = keep[bi[hit]]
    return out


def test_segments_blocked_equals_the_dense_pair_table() -> None:
    """The binary-searched candidate pairs give exactly the dense table's answer (issue 25: the radar's
    occlusion must not change a byte), also with the origin over a footprint, segments wrapping through
    +-pi and several blockers per segment."""
    rng = np.random.default_rng(3)
    for trial in range(30):
        origin = np.r_[rng.uniform(-50, 50, 2), rng.uniform(0.3, 2.0)]
        solids = _random_world(rng, 150, origin)
        if trial % 3 == 0:  # a box right over the origin: every azimuth is a candidate
            solids = Solids.concat([solids, Solids(np.r_[origin[:2], 1.0][None], np.array([[2.0, 1.0, 1.0]]), np.zeros(1),
                                                   np.zeros(1, np.float32), np.zeros(1, np.int16), np.array([999], np.int32))])
        n = 300
        az = rng.uniform(-np.pi, np.pi, n)
        az[:20], az[20:40] = np.pi - rng.uniform(0, 1e-3, 20), -np.pi + rng.uniform(0, 1e-3, 20)  # along the cut at +-pi
        r = rng.uniform(0.5, 120.0, n)
        ends = np.c_[origin[0] + r * np.cos(az), origin[1] + r * np.sin(az), rng.uniform(0.0, 5.0, n)]
        skip = rng.choice(np.r_[solids.owner, -9], n).astype(np.int32)
        got = segments_blocked(origin, ends, solids, skip)
        ref = _segments_blocked_dense(origin, ends, solids, skip)
        assert got.dtype == ref.dtype and np.array_equal(got, ref), trial
        assert (got >= 0).sum() > 20


def test_segments_blocked_batch_gives_each_view_its_own_answer() -> None:
    """The radar's occlusion of a batch of sweeps (issue 25) in one call: each view, with its own origin and
    solids (some with none, some without segments), gets exactly what segments_blocked gives it alone."""
    from lirafusion.sim.raycast import segments_blocked_batch

    rng = np.random.default_rng(5)
    for trial in range(8):
        nv = 5
        origins = np.c_[rng.uniform(-20, 20, (nv, 2)), rng.uniform(0.3, 2.0, nv)]
        solids = [_random_world(rng, int(rng.integers(40, 160)), o) for o in origins]
        if trial % 2:
            solids[1] = Solids.empty()
            solids[3] = Solids.concat([solids[3], Solids(np.r_[origins[3, :2], 1.0][None], np.array([[2.0, 1.0, 1.0]]),
                                                         np.zeros(1), np.zeros(1, np.float32), np.zeros(1, np.int16),
                                                         np.array([999], np.int32))])
        counts = rng.integers(0, 200, nv)
        counts[2] = 0 if trial % 3 == 0 else counts[2]
        ends, skips, alone = [], [], []
        for o, sv, n in zip(origins, solids, counts):
            az, r = rng.uniform(-np.pi, np.pi, n), rng.uniform(0.5, 120.0, n)
            e = np.c_[o[0] + r * np.cos(az), o[1] + r * np.sin(az), rng.uniform(0.0, 5.0, n)]
            sk = rng.choice(np.r_[sv.owner, -9], n).astype(np.int32)
            ends.append(e)
            skips.append(sk)
            alone.append(segments_blocked(o, e, sv, sk))
        got = segments_blocked_batch(origins, np.concatenate(ends), np.repeat(np.arange(nv), counts), solids,
                                     np.concatenate(skips))
        assert got.dtype == np.int32 and np.array_equal(got, np.concatenate(alone)), trial
        assert (got >= 0).sum() > 20
