"""Where the velocity error (AVE) of a checkpoint comes from, on a dataset's val split.

    python benchmarks/velocity_errors.py --checkpoint assets/zoo/full_cs [--cache /tmp/vel_full_cs.npz]
                                         [--dataroot DIR --version V] [--max-frames N] [--json OUT]
                                         [--doppler] [--zero-dt | --zero-radar-velocity | --shuffle-lidar]

Predicts every val keyframe once (the predictions are kept in `--cache`, an .npz, and read back on a
second run), builds the evaluation's own filtered set (`build_eval_set`) and its matching at the TP
threshold (2 m), and prints, over those true positives (the pairs AVE averages over):
- the GT speed distribution of the eval's GT boxes per class (the share of still and moving objects);
- the velocity error per class, per GT speed band and per range band, with the mean GT and predicted
  speeds and each band's share of the summed error;
- for moving GT: predicted against GT speed (ratio, least-squares slope) and the cosine of their
  directions;
- frame checks: the error if the prediction were read in another frame (not rotated to global, or with
  the ego velocity added / removed), which would be lower were the prediction in that frame;
- counterfactual AVEs, recomputed by the evaluation itself (`compute_metrics`) with the matched
  predictions' velocities replaced: zero everywhere; GT on still objects and 0 on moving ones; GT on
  still objects only; GT on moving ones only; the GT speed along the predicted direction; the predicted
  speed along the GT direction;
- heading errors of the same pairs (flips against small errors, moving against still, by range) and how
  often the predicted velocity lies along the predicted heading;
- with `--doppler`, the evaluation re-run with each box's velocity read from the radar's Doppler alone
  (`doppler_velocity`, a diagnostic of what the radar holds, not the model);
- input ablations at test: `--zero-dt` (LiDAR time), `--zero-radar-velocity`, `--shuffle-lidar`.
The per-pair work is `lirafusion/eval/velocity_errors.py`; docs/design.md §1 (the head's velocity code).
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from lirafusion.eval.velocity_errors import (  # noqa: E402
    MOVING_MPS, RANGE_BANDS_M, SPEED_BANDS_MPS, STILL_MPS, counterfactual_velocities, match_tp_pairs,
)

log = logging.getLogger("velocity_errors")
CHUNK = 40  # keyframes predicted at a time; only their boxes are kept (points dropped)


def _predict(args, model, config, frames, tokens):
    from lirafusion.data.schema import LIDAR
    from lirafusion.model.predict import predict

    light, preds = [], {}
    for i in range(0, len(tokens), CHUNK):
        fr, pr = predict(model, frames, tokens[i : i + CHUNK], config.input, progress=False)
        light += [replace(f, lidar=LIDAR.empty()) for f in fr]  # radar kept (small) for the Doppler read-out
        preds.update(pr)
        log.info("predicted %d / %d", min(i + CHUNK, len(tokens)), len(tokens))
    return light, preds


class _Altered:
    """A frame source whose frames are altered before the model sees them (input ablations): LiDAR rows in
    a random per-keyframe order, the LiDAR dt column set to 0, or the radar's vx_comp / vy_comp set to 0."""

    def __init__(self, frames, shuffle: bool = False, zero_dt: bool = False, zero_radar_velocity: bool = False) -> None:
        self.frames, self.shuffle, self.zero_dt, self.zero_radar_velocity = frames, shuffle, zero_dt, zero_radar_velocity

    def frame(self, token: str):
        from lirafusion.data.augment import shuffle_lidar
        from lirafusion.data.schema import LIDAR, RADAR

        f = self.frames.frame(token)
        if self.shuffle:
            seed = int.from_bytes(token.encode()[-8:].ljust(8, b"0"), "little")
            f = shuffle_lidar(f, np.random.default_rng(seed))
        if self.zero_dt or self.zero_radar_velocity:
            lidar, radar = f.lidar.copy(), f.radar.copy()
            if self.zero_dt:
                lidar[:, LIDAR.index("dt")] = 0.0
            if self.zero_radar_velocity:
                radar[:, RADAR.indices("vx_comp", "vy_comp")] = 0.0
            f = replace(f, lidar=lidar, radar=radar)
        return f


def _save(path: Path, tokens: list[str], preds, inputs: str) -> None:
    arr = [preds[t].as_array() for t in tokens]
    np.savez_compressed(
        path, tokens=np.array(tokens), inputs=np.array(inputs), counts=np.array([len(a) for a in arr]),
        boxes=np.concatenate(arr) if arr else np.zeros((0, 9)),
        labels=np.concatenate([preds[t].labels for t in tokens]),
        scores=np.concatenate([preds[t].scores for t in tokens]),
    )


def _load(path: Path):
    from lirafusion.data.frame import Boxes

    z = np.load(path, allow_pickle=False)
    tokens = [str(t) for t in z["tokens"]]
    inputs = str(z["inputs"]) if "inputs" in z else "as loaded"
    bounds = np.concatenate([[0], np.cumsum(z["counts"])])
    preds = {t: Boxes.from_array(z["boxes"][a:b], z["labels"][a:b], z["scores"][a:b])
             for t, a, b in zip(tokens, bounds[:-1], bounds[1:])}
    return tokens, preds, inputs


def _light_frames(frames, tokens):
    from lirafusion.data.schema import LIDAR

    out = []
    for t in tokens:
        f = frames.frame(t)
        out.append(replace(f, lidar=LIDAR.empty()))
    return out


def _ego_velocity(nusc, frames) -> np.ndarray:
    """(S, 2) global ego velocity at each keyframe, from the LIDAR_TOP sweeps before and after it."""
    out = np.zeros((len(frames), 2))
    for i, f in enumerate(frames):
        sd = nusc.get("sample_data", nusc.get("sample", f.sample_token)["data"]["LIDAR_TOP"])
        a = nusc.get("sample_data", sd["prev"]) if sd["prev"] else sd
        b = nusc.get("sample_data", sd["next"]) if sd["next"] else sd
        if a is b:
            continue
        pa, pb = (np.array(nusc.get("ego_pose", s["ego_pose_token"])["translation"][:2]) for s in (a, b))
        out[i] = (pb - pa) / ((b["timestamp"] - a["timestamp"]) * 1e-6)
    return out


def _fmt_band(name: str, sel: np.ndarray, p, total_err: float) -> str:
    n = int(sel.sum())
    if n == 0:
        return f"  {name:<16} n=    0"
    e = p.error[sel]
    return (f"  {name:<16} n={n:5d}  GT speed {p.gt_speed[sel].mean():5.2f}  pred speed {p.pred_speed[sel].mean():5.2f}"
            f"  err mean {e.mean():5.2f} median {np.median(e):5.2f}  share of summed err {e.sum() / total_err:5.1%}")


def report(es, config, ego_vel: np.ndarray) -> dict:
    from lirafusion.classes import CLASSES
    from lirafusion.eval.detection_metrics import compute_metrics

    pairs = match_tp_pairs(es, config, ego_vel)
    base = compute_metrics(es, config)
    out: dict = {"samples": len(es.samples), "tp_pairs": int(len(pairs.error)), "classes": {}}
    print(f"{len(es.samples)} samples; {len(pairs.error)} TP pairs at {config.dist_th_tp:g} m with known GT velocity")
    print(f"eval: mAVE {base.tp_errors['vel_err']:.3f}")

    # GT speed distribution of the eval's GT (filtered: class range, boxes with points)
    gsp = np.hypot(es.gt.velocity[:, 0], es.gt.velocity[:, 1])
    print("\nGT speed distribution (eval-filtered GT):")
    edges = [b[0] for b in SPEED_BANDS_MPS] + [np.inf]
    for c in config.classes:
        sel = (es.gt.label == CLASSES.index(c)) & np.isfinite(gsp)
        if not sel.any():
            continue
        h = np.histogram(gsp[sel], bins=edges)[0] / sel.sum()
        mv = gsp[sel] > STILL_MPS
        print(f"  {c:<20} n={int(sel.sum()):5d}  " + " ".join(f"{lo:g}-{hi:g}:{x:4.0%}" for (lo, hi), x in zip(SPEED_BANDS_MPS, h))
              + f"  moving mean {gsp[sel][mv].mean() if mv.any() else float('nan'):.2f} m/s")
        out["classes"].setdefault(c, {})["gt_speed_hist"] = h.tolist()

    print(f"\nTP velocity error by class (plain mean over TP pairs; the eval's AVE weights by recall):")
    for c in config.classes:
        sel = pairs.label == CLASSES.index(c)
        if not sel.any() or np.isnan(base.label_tp_errors[c]["vel_err"]):
            continue
        tot = pairs.error[sel].sum()
        print(f"{c} (eval AVE {base.label_tp_errors[c]['vel_err']:.3f}):")
        rows = {"all": sel}
        for lo, hi in SPEED_BANDS_MPS:
            rows[f"GT {lo:g}-{hi:g} m/s"] = sel & (pairs.gt_speed >= lo) & (pairs.gt_speed < hi)
        for lo, hi in RANGE_BANDS_M:
            rows[f"range {lo:g}-{hi:g} m"] = sel & (pairs.ego_dist >= lo) & (pairs.ego_dist < hi)
        for k, m in rows.items():
            print(_fmt_band(k, m, pairs, tot))
        mv = sel & (pairs.gt_speed > MOVING_MPS)
        d = {"eval_ave": base.label_tp_errors[c]["vel_err"], "pairs": int(sel.sum()),
             "mean_err": float(pairs.error[sel].mean()),
             "bands": {k: {"n": int(m.sum()), "gt_speed": float(pairs.gt_speed[m].mean()) if m.any() else None,
                           "pred_speed": float(pairs.pred_speed[m].mean()) if m.any() else None,
                           "err": float(pairs.error[m].mean()) if m.any() else None,
                           "err_share": float(pairs.error[m].sum() / tot) if m.any() else None} for k, m in rows.items()}}
        if mv.sum() >= 3:
            g, q = pairs.gt_speed[mv], pairs.pred_speed[mv]
            cos = pairs.cosine[mv]
            slope = float((g * q).sum() / (g * g).sum())
            print(f"  moving (> {MOVING_MPS:g} m/s, n={int(mv.sum())}): pred/GT speed median {np.median(q / g):.2f}, "
                  f"LSQ slope {slope:.2f}; cos(GT, pred) median {np.median(cos):.2f}, share cos>0.9 {np.mean(cos > 0.9):.0%}, "
                  f"cos<0 {np.mean(cos < 0):.0%}; err along GT dir {np.mean(np.abs(pairs.err_along[mv])):.2f}, "
                  f"across {np.mean(np.abs(pairs.err_across[mv])):.2f}")
            r = q / g
            bins = np.histogram(r, bins=[-np.inf, 0.2, 0.8, 1.2, np.inf])[0] / len(r)
            print(f"    pred/GT speed <0.2: {bins[0]:.0%}, 0.2-0.8: {bins[1]:.0%}, 0.8-1.2: {bins[2]:.0%}, >1.2: {bins[3]:.0%}")
            d["moving_ratio_hist"] = bins.tolist()
            d["moving"] = {"n": int(mv.sum()), "speed_ratio_median": float(np.median(q / g)), "slope": slope,
                           "cos_median": float(np.median(cos)), "cos_gt_0.9": float(np.mean(cos > 0.9)),
                           "cos_lt_0": float(np.mean(cos < 0))}
        st = sel & (pairs.gt_speed < STILL_MPS)
        if st.any():
            print(f"  still (< {STILL_MPS:g} m/s, n={int(st.sum())}): predicted speed mean {pairs.pred_speed[st].mean():.2f}, "
                  f"> 1 m/s in {np.mean(pairs.pred_speed[st] > 1):.0%}")
            d["still_pred_speed"] = float(pairs.pred_speed[st].mean())
        out["classes"].setdefault(c, {}).update(d)

    out["heading"] = heading_section(es, config, pairs)

    print("\nFrame checks (mean TP error over all classes if the predicted velocity were in another frame):")
    frame = {"as evaluated (LiDAR -> global)": pairs.error,
             "not rotated to global (LiDAR-frame values read as global)": np.linalg.norm(pairs.pred_lidar - pairs.gt_v, axis=1),
             "rotated the wrong way (R^T instead of R)": np.linalg.norm(pairs.pred_wrong_rot - pairs.gt_v, axis=1),
             "plus ego velocity (prediction ego-relative)": np.linalg.norm(pairs.pred_v + pairs.ego_v - pairs.gt_v, axis=1),
             "minus ego velocity": np.linalg.norm(pairs.pred_v - pairs.ego_v - pairs.gt_v, axis=1)}
    for k, v in frame.items():
        print(f"  {k:<60} {v.mean():.3f}")
    out["frame_checks"] = {k: float(v.mean()) for k, v in frame.items()}

    print("\nCounterfactual AVE, the evaluation recomputed with the matched predictions' velocities replaced:")
    cf = {}
    for name, vel in counterfactual_velocities(es, pairs).items():
        m = compute_metrics(replace(es, pred=replace(es.pred, velocity=vel)), config)
        per = {c: m.label_tp_errors[c]["vel_err"] for c in config.classes if not np.isnan(m.label_tp_errors[c]["vel_err"])}
        cf[name] = {"mAVE": m.tp_errors["vel_err"], "per_class": per}
        print(f"  {name:<44} mAVE {m.tp_errors['vel_err']:.3f}  " + " ".join(f"{c[:5]} {v:.2f}" for c, v in per.items()))
    out["counterfactual"] = cf
    return out


def _shares(err: np.ndarray) -> str:
    if not len(err):
        return "n=    0"
    return (f"n={len(err):5d} mean {err.mean():.2f} rad  <30deg {np.mean(err < np.radians(30)):4.0%}  "
            f">150deg {np.mean(err > np.radians(150)):4.0%}  between {np.mean((err >= np.radians(30)) & (err <= np.radians(150))):4.0%}")


def heading_section(es, config, pairs) -> dict:
    """Heading errors of the same TP pairs: flips against small errors, moving against still, by range; and
    whether the predicted velocity follows the predicted heading (its front) rather than the motion."""
    from lirafusion.classes import CLASSES

    print("\nHeading error of the TP pairs (AOE's pairs; the eval's AOE weights by recall):")
    out = {}
    gv = es.gt.velocity
    gsp = np.hypot(gv[:, 0], gv[:, 1])
    for c in ("car", "truck", "bus", "pedestrian", "motorcycle", "bicycle"):
        if c not in config.classes:
            continue
        sel = pairs.label == CLASSES.index(c)
        if not sel.any():
            continue
        err = pairs.heading_error
        mv = sel & (pairs.gt_speed > MOVING_MPS)
        st = sel & (pairs.gt_speed < STILL_MPS)
        rows = {"all": sel, "moving": mv, "still": st}
        for lo, hi in RANGE_BANDS_M:
            rows[f"{lo:g}-{hi:g} m"] = sel & (pairs.ego_dist >= lo) & (pairs.ego_dist < hi)
        print(f"{c}:")
        for k, m in rows.items():
            print(f"  {k:<10} {_shares(err[m])}")
        d = {k: {"n": int(m.sum()), "mean": float(err[m].mean()) if m.any() else None,
                 "near_0": float(np.mean(err[m] < np.radians(30))) if m.any() else None,
                 "near_pi": float(np.mean(err[m] > np.radians(150))) if m.any() else None} for k, m in rows.items()}
        if sel.any():
            flips = err > np.radians(150)
            d["aoe_share_from_flips"] = float(err[sel & flips].sum() / max(err[sel].sum(), 1e-9))
            print(f"  share of the summed heading error in flips (>150 deg): {d['aoe_share_from_flips']:.0%}")
        if mv.sum() >= 3:
            flip = err[mv] > np.pi / 2
            rev = pairs.cosine[mv] < 0
            vh = pairs.velocity_heading_cosine[mv]
            moving_pred = pairs.pred_speed[mv] > 0.5
            print(f"  moving: heading flipped (>90 deg) {np.mean(flip):.0%}; velocity reversed (cos<0) {np.mean(rev):.0%}; "
                  f"reversed given flipped {np.mean(rev[flip]) if flip.any() else float('nan'):.0%}, given not flipped "
                  f"{np.mean(rev[~flip]) if (~flip).any() else float('nan'):.0%}; predicted velocity along the predicted heading "
                  f"(cos > 0.9, of predictions > 0.5 m/s) {np.mean(vh[moving_pred] > 0.9) if moving_pred.any() else float('nan'):.0%}, "
                  f"against it (cos < -0.9) {np.mean(vh[moving_pred] < -0.9) if moving_pred.any() else float('nan'):.0%}")
            d["moving_flip"] = float(np.mean(flip))
            d["moving_reversed"] = float(np.mean(rev))
            d["reversed_given_flip"] = float(np.mean(rev[flip])) if flip.any() else None
            d["reversed_given_no_flip"] = float(np.mean(rev[~flip])) if (~flip).any() else None
        g = (es.gt.label == CLASSES.index(c)) & np.isfinite(gsp) & (gsp > MOVING_MPS)
        if g.any():
            off = np.abs((es.gt.yaw[g] - np.arctan2(gv[g, 1], gv[g, 0]) + np.pi) % (2 * np.pi) - np.pi)
            print(f"  GT yaw vs GT direction of motion (n={int(g.sum())}): median {np.degrees(np.median(off)):.1f} deg, "
                  f"p99 {np.degrees(np.percentile(off, 99)):.1f} deg, > 90 deg {np.mean(off > np.pi / 2):.1%}")
            d["gt_yaw_vs_motion_median_deg"] = float(np.degrees(np.median(off)))
            d["gt_yaw_vs_motion_over_90"] = float(np.mean(off > np.pi / 2))
        out[c] = d
    return out


def doppler_section(light, preds, det) -> dict:
    """The evaluation re-run with each prediction's velocity replaced by the radar's Doppler read-out
    (`doppler_velocity`), and with its heading also turned by pi where that read-out says it moves
    backwards: what the radar's returns alone hold about velocity and the direction of motion, next
    to what the model made of them."""
    from lirafusion.data.frame import Boxes
    from lirafusion.data.schema import RADAR
    from lirafusion.eval.detection_metrics import compute_metrics
    from lirafusion.eval.eval_set import build_eval_set
    from lirafusion.eval.velocity_errors import doppler_velocity

    vel_only, with_yaw, n_dec, n_all = {}, {}, 0, 0
    for f in light:
        b = preds[f.sample_token]
        v, dec = doppler_velocity(b.center, b.lwh, b.yaw, b.velocity, RADAR.cols(f.radar, "x", "y"),
                                  RADAR.cols(f.radar, "vx_comp", "vy_comp"), RADAR.col(f.radar, "dt"))
        n_dec, n_all = n_dec + int(dec.sum()), n_all + len(b)
        vel_only[f.sample_token] = Boxes(b.center, b.lwh, b.yaw, v, b.labels, b.scores, b.classes)
        back = dec & ((v * np.stack([np.cos(b.yaw), np.sin(b.yaw)], 1)).sum(1) < -1.0)
        yaw = np.where(back, b.yaw + np.pi, b.yaw)
        with_yaw[f.sample_token] = Boxes(b.center, b.lwh, yaw, v, b.labels, b.scores, b.classes)  # the same velocity
    print(f"\nRadar Doppler read-out (diagnostic, not the model): {n_dec} of {n_all} predictions decided by radar")
    out = {"decided": n_dec, "predictions": n_all}
    for name, p in (("Doppler velocity", vel_only), ("Doppler velocity + heading turned where it moves backwards", with_yaw)):
        m = compute_metrics(build_eval_set(light, p, det), det)
        per = {c: m.label_tp_errors[c]["vel_err"] for c in det.classes if not np.isnan(m.label_tp_errors[c]["vel_err"])}
        print(f"  {name:<58} mAVE {m.tp_errors['vel_err']:.3f} mAOE {m.tp_errors['orient_err']:.3f} car AOE "
              f"{m.label_tp_errors['car']['orient_err']:.3f} NDS {m.nd_score:.4f} | " + " ".join(f"{c[:5]} {v:.2f}" for c, v in per.items()))
        out[name] = {"mAVE": m.tp_errors["vel_err"], "mAOE": m.tp_errors["orient_err"], "car_AOE": m.label_tp_errors["car"]["orient_err"],
                     "NDS": m.nd_score, "per_class_AVE": per}
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", type=Path, required=True)
    ap.add_argument("--dataroot", type=Path, default=None)
    ap.add_argument("--version", default=None)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--max-frames", type=int, default=None, help="only the first N val frames (smoke runs)")
    ap.add_argument("--cache", type=Path, default=None, help="an .npz of the predictions: read if it exists, else written")
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--shuffle-lidar", action="store_true",
                    help="shuffle each keyframe's LiDAR rows before predicting (seeded), as training's PointShuffle does: "
                         "which points the voxels' 10-point cap keeps then no longer favours the newest sweep")
    ap.add_argument("--doppler", action="store_true",
                    help="also re-score with each prediction's velocity read from the radar's Doppler (a diagnostic)")
    ap.add_argument("--zero-dt", action="store_true", help="input ablation: every LiDAR point's dt set to 0")
    ap.add_argument("--zero-radar-velocity", action="store_true", help="input ablation: radar vx_comp, vy_comp set to 0")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(message)s")

    from checkpoint_on_val import checkpoint_on_val
    from lirafusion.eval.config import DetectionConfig
    from lirafusion.eval.eval_set import build_eval_set

    model, config, frames, tokens, dataroot = checkpoint_on_val(args.checkpoint, args.dataroot, args.version,
                                                                args.threads, args.max_frames)
    inputs = ", ".join(n for n, on in (("shuffled LiDAR", args.shuffle_lidar), ("dt = 0", args.zero_dt),
                                         ("radar velocity = 0", args.zero_radar_velocity)) if on) or "as loaded"
    if args.cache is not None and args.cache.exists():
        cached, preds, cached_inputs = _load(args.cache)
        if cached != tokens:
            sys.exit(f"--cache {args.cache}: holds {len(cached)} other keyframes than the {len(tokens)} asked for")
        if cached_inputs != inputs:
            sys.exit(f"--cache {args.cache}: predicted from inputs '{cached_inputs}', not '{inputs}' as asked")
        light = _light_frames(frames, tokens)
        log.info("read %d keyframes' predictions from %s", len(tokens), args.cache)
    else:
        log.info("%s on %d val frames of %s", args.checkpoint, len(tokens), dataroot)
        altered = args.shuffle_lidar or args.zero_dt or args.zero_radar_velocity
        source = _Altered(frames, args.shuffle_lidar, args.zero_dt, args.zero_radar_velocity) if altered else frames
        light, preds = _predict(args, model, config, source, tokens)
        if args.cache is not None:
            _save(args.cache, tokens, preds, inputs)
    det = DetectionConfig.for_classes(config.classes)
    es = build_eval_set(light, preds, det)
    out = report(es, det, _ego_velocity(frames.nusc, light))
    if args.doppler:
        out["doppler"] = doppler_section(light, preds, det)
    out["checkpoint"] = str(args.checkpoint)
    if args.json:
        args.json.write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
