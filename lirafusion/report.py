"""The report (`main.py report`): the paper's tables, computed on the simulator's validation split for
every zoo model.

Writes a Markdown report (generated, never typed) and the raw numbers beside it as JSON: variants x NDS,
mAP, per-class AP and TP errors (tables III, VI, VII style), the distance breakdown (table IV), the
weather breakdown (table V), radar on vs off for every fusion model, latency per variant, and how far
the recomputed metrics are from each checkpoint's committed val_metrics.json.

Evaluating a variant runs it twice over the validation split (radar on and off); a variant whose
checkpoint and dataset are unchanged since the previous report (same fingerprint in the JSON beside
it) keeps its accuracy numbers, so adding one model re-evaluates one model. Latency is measured anew
every time (it depends on the machine's load); `--fresh` recomputes every variant, `--fresh NAME ...` those named.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import platform
import statistics
from datetime import datetime, timezone
from pathlib import Path

import torch

from lirafusion.data.nuscenes_frames import NuScenesFrames
from lirafusion.eval.breakdowns import breakdowns
from lirafusion.eval.official import eval_split_for
from lirafusion.eval.validation import ValidationResult, max_difference
from lirafusion.model.checkpoint import load_checkpoint
from lirafusion.model.checkpoint_files import folder_checkpoint
from lirafusion.model.detector import apply_precision
from lirafusion.model.inputs import frames_to_batch
from lirafusion.model.predict import EVAL_BATCH_SIZE, predict
from lirafusion.run_files import VAL_METRICS_FILE
from lirafusion.sim.datasets import read_stamp
from lirafusion.zoo import ALL_VARIANTS, checkpoint_dir

log = logging.getLogger(__name__)

# The published numbers reachable from here: the official repository's README table (LiRaFusion with
# TransHead vs FUTR3D-LO, nuScenes, in %). The paper's own ablation, distance and weather tables were not
# reachable, so the report compares gains over LiDAR-only with these two rows only.
PAPER_REFERENCE = {
    "source": "README of github.com/Song-Jingyu/LiRaFusion (TransHead, nuScenes)",
    "lo": {"name": "FUTR3D-LO", "NDS": 65.74, "mAP": 59.39},
    "full": {"name": "LiRaFusion", "NDS": 66.69, "mAP": 60.11},
}

TP_COLUMNS = (("trans_err", "mATE"), ("scale_err", "mASE"), ("orient_err", "mAOE"), ("vel_err", "mAVE"),
              ("attr_err", "mAAE"))


def _f(x, digits: int = 3) -> str:
    return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.{digits}f}"


def _table(head: list[str], rows: list[list[str]]) -> str:
    return "\n".join(["| " + " | ".join(head) + " |", "|" + "---|" * len(head)] + ["| " + " | ".join(r) + " |" for r in rows])


def evaluate_variant(model, config, frames, tokens: list[str], radar_enabled: bool) -> dict:
    val_frames, preds = predict(model, frames, tokens, config.input, EVAL_BATCH_SIZE, radar_enabled=radar_enabled)
    return breakdowns(val_frames, preds).to_dict()


def latency_ms(model, config, frames, tokens: list[str], n: int = 20) -> dict[str, float]:
    """Median per-stage and end-to-end latency in the model's current precision, one frame per forward,
    after two warm-up frames."""
    picked = [frames.frame(t) for t in tokens[: n + 2]]
    per_stage: dict[str, list[float]] = {}
    for i, f in enumerate(picked):
        det = model.detect(frames_to_batch([f], config.input))[0]
        if i >= 2:
            for k, v in det.timings.to_dict().items():
                per_stage.setdefault(k, []).append(v)
    return {k: statistics.median(v) for k, v in per_stage.items()}


def fingerprint(stem: Path, dataroot: Path, split: str) -> str:
    """What a variant's accuracy numbers depend on: the checkpoint's bytes, the dataset's stamp, the split."""
    h = hashlib.sha256()
    for suffix in (".safetensors", ".json"):
        h.update(stem.with_suffix(suffix).read_bytes())
    stamp = read_stamp(dataroot)
    # A dataset the simulator did not write has no stamp: its table folder's modification times stand in.
    h.update(json.dumps(stamp, sort_keys=True).encode() if stamp is not None else
             str(sorted((p.name, p.stat().st_mtime_ns) for p in Path(dataroot).glob("v1.0-*/*.json"))).encode())
    h.update(split.encode())
    return h.hexdigest()


def difference_to_committed(stem: Path, radar_on: dict) -> float | None:
    """Largest difference between recomputed radar-on metrics and the committed val_metrics.json (None: none)."""
    committed = stem.parent / VAL_METRICS_FILE
    if not committed.exists():
        return None
    return max_difference(radar_on["overall"], ValidationResult.read(committed).metrics)


def build_report(zoo: Path, dataroot: Path, version: str, previous: dict | None = None,
                 refresh: tuple[str, ...] = (), latency_threads: int = 2) -> tuple[str, dict]:
    """The report's Markdown and numbers; `previous` (an earlier report's JSON) supplies unchanged variants
    except those named in `refresh`. Accuracy runs with the current torch threads, latency with `latency_threads`."""
    present = [(v, checkpoint_dir(v, zoo)) for v in ALL_VARIANTS]
    present = [(v, d) for v, d in present if d is not None]
    if not present:
        raise FileNotFoundError(f"{zoo}: no zoo checkpoints (train them: see README, 'Model zoo')")
    split = eval_split_for(version)
    results: dict = {"dataroot": str(dataroot), "version": version, "split": split, "latency_threads": latency_threads,
                     "variants": {}}
    for v, d in present:
        stem = folder_checkpoint(d)
        model, cfg = load_checkpoint(stem)  # once: the accuracy runs in fp32, then latency in fp32 and bf16
        frames = NuScenesFrames.for_inputs(dataroot, version, cfg.input)
        tokens = frames.sample_tokens(frames.split_scene_names(split))
        key = fingerprint(stem, Path(dataroot), split)
        old = ((previous or {}).get("variants") or {}).get(v.name)
        if old is not None and old.get("fingerprint") == key and v.name not in refresh:
            log.info("report: %s unchanged since the previous report; keeping its accuracy numbers", v.name)
            entry = {k: old[k] for k in ("radar_on", "radar_off", "num_frames", "evaluated", "threads") if k in old}
        else:
            log.info("report: %s over %d %s frames", v.name, len(tokens), split)
            entry = {"radar_on": evaluate_variant(model, cfg, frames, tokens, True), "num_frames": len(tokens),
                     "evaluated": f"{datetime.now(timezone.utc):%Y-%m-%d %H:%M UTC}", "threads": torch.get_num_threads()}
            if v.fusion.uses_radar:
                entry["radar_off"] = evaluate_variant(model, cfg, frames, tokens, False)
        entry["fingerprint"] = key
        entry["difference_to_committed"] = difference_to_committed(stem, entry["radar_on"])
        eval_threads = torch.get_num_threads()
        torch.set_num_threads(latency_threads)
        try:
            entry["latency_ms"] = latency_ms(model, cfg, frames, tokens)
            apply_precision(model, "bf16")
            entry["latency_ms_bf16"] = latency_ms(model, cfg, frames, tokens)
        finally:
            torch.set_num_threads(eval_threads)
        results["variants"][v.name] = entry
    return render(results), results


def render(results: dict) -> str:
    variants = results["variants"]
    any_v = next(iter(variants.values()))
    classes = list(any_v["radar_on"]["overall"]["mean_dist_aps"])
    lines = [
        "# Results on the simulator's validation split",
        "",
        f"Generated by `python main.py report` on {datetime.now(timezone.utc):%Y-%m-%d %H:%M UTC} "
        f"({platform.processor() or platform.machine()}, {torch.get_num_threads()} threads); data "
        f"`{results['version']}` split `{results['split']}`, {any_v['num_frames']} keyframes. Every number below "
        "is computed by that command from the committed checkpoints in `assets/zoo/`; nothing is typed in.",
        "",
        "## Main table: NDS, mAP and TP errors (tables III / VI / VII style)",
        "",
    ]
    rows = []
    for name, e in variants.items():
        o = e["radar_on"]["overall"]
        rows.append([name, _f(o["nd_score"]), _f(o["mean_ap"]), *(_f(o["tp_errors"][k]) for k, _ in TP_COLUMNS)])
    lines += [_table(["variant", "NDS", "mAP", *(c for _, c in TP_COLUMNS)], rows), "", "## AP per class", ""]
    rows = [[name, *(_f(e["radar_on"]["overall"]["mean_dist_aps"][c]) for c in classes)] for name, e in variants.items()]
    lines += [_table(["variant", *classes], rows), "", "## By distance from the ego (table IV style): mAP / NDS", ""]
    bands = list(any_v["radar_on"]["by_distance"])
    rows = [[name, *(f"{_f(e['radar_on']['by_distance'][b]['mean_ap'])} / {_f(e['radar_on']['by_distance'][b]['nd_score'])}"
                     for b in bands)] for name, e in variants.items()]
    lines += [_table(["variant", *bands], rows), "", "## By weather (table V style): mAP / NDS", ""]
    weathers = list(any_v["radar_on"]["by_weather"])
    rows = [[name, *(f"{_f(e['radar_on']['by_weather'][w]['mean_ap'])} / {_f(e['radar_on']['by_weather'][w]['nd_score'])}"
                     for w in weathers)] for name, e in variants.items()]
    lines += [_table(["variant", *weathers], rows), "",
              "## Sensor failure: radar on vs off (the same checkpoint fed no radar)", ""]
    rows = []
    for name, e in variants.items():
        if "radar_off" not in e:
            continue
        on, off = e["radar_on"]["overall"], e["radar_off"]["overall"]
        rows.append([name, _f(on["nd_score"]), _f(off["nd_score"]), _f(on["mean_ap"]), _f(off["mean_ap"]),
                     _f(on["tp_errors"]["vel_err"]), _f(off["tp_errors"]["vel_err"])])
    lines += [_table(["variant", "NDS on", "NDS off", "mAP on", "mAP off", "mAVE on", "mAVE off"], rows), "",
              f"## Latency per frame (ms, median of 20 validation frames, batch 1, {results.get('latency_threads', '-')} threads)", "",
              "Stages in fp32; `bf16` is the end-to-end time with bf16 sparse features, bf16 autocast and "
              "channels-last (the detector's fast mode, `Precision.BF16`). Measured when the report runs: "
              "the machine's load at that time counts.", ""]
    stages = sorted({k for e in variants.values() for k in e["latency_ms"] if k != "total"})
    rows = [[name, _f(e["latency_ms"].get("total"), 1), _f(e.get("latency_ms_bf16", {}).get("total"), 1),
             *(_f(e["latency_ms"].get(s), 1) for s in stages)] for name, e in variants.items()]
    lines += [_table(["variant", "fp32", "bf16", *stages], rows), "",
              "## Reproduction: recomputed vs committed validation metrics", "",
              "The largest absolute difference over mAP, NDS, every per-class AP and TP error between this "
              "report's radar-on numbers and the checkpoint's `val_metrics.json` (written at the end of training); "
              "`python main.py eval --checkpoint assets/zoo/<variant>` prints the same comparison.", ""]
    rows = [[name, e.get("evaluated", "-"), str(e.get("threads", "-")), _f(e["radar_on"]["overall"]["mean_ap"], 6),
             _f(e["radar_on"]["overall"]["nd_score"], 6),
             "-" if e.get("difference_to_committed") is None else f"{e['difference_to_committed']:.3g}"]
            for name, e in variants.items()]
    lines += [_table(["variant", "evaluated", "threads", "mAP", "NDS", "largest difference"], rows), ""]
    lines += _paper_comparison(variants)
    return "\n".join(lines)


def _paper_comparison(variants: dict) -> list[str]:
    """Gains over LiDAR-only here next to the published gain (points of NDS / mAP, x100)."""
    if "lo" not in variants:
        return []
    ref, base = PAPER_REFERENCE, variants["lo"]["radar_on"]["overall"]
    paper = (ref["full"]["NDS"] - ref["lo"]["NDS"], ref["full"]["mAP"] - ref["lo"]["mAP"])
    lines = ["## Gain over LiDAR-only, here and in the published numbers", "",
             f"Published ({ref['source']}): {ref['full']['name']} {ref['full']['NDS']:.2f} NDS / "
             f"{ref['full']['mAP']:.2f} mAP vs {ref['lo']['name']} {ref['lo']['NDS']:.2f} / {ref['lo']['mAP']:.2f}: "
             f"{paper[0]:+.2f} NDS, {paper[1]:+.2f} mAP points. Here, in points (x100), over `lo`:", ""]
    rows = []
    for name, e in variants.items():
        if name == "lo":
            continue
        o = e["radar_on"]["overall"]
        rows.append([name, f"{100 * (o['nd_score'] - base['nd_score']):+.2f}", f"{100 * (o['mean_ap'] - base['mean_ap']):+.2f}"])
    return lines + [_table(["variant", "NDS gain", "mAP gain"], rows), ""]
