"""The report (`main.py report`): the paper's tables, computed on the simulator's validation split for
every zoo model of both heads.

Writes a Markdown report (generated, never typed) and the raw numbers beside it as JSON. The tables are
named and laid out as the paper's (`lirafusion/paper_tables.py`), once per head: the TransHead models in
Table I (NDS, mAP, AP per class), the CenterHead models in Table II; then for each head TP errors and
runtime (IV), mAP by distance (V), by weather (VI), the fusion ablation (VII) and the gate ablation
(VIII), each with the published rows beside ours; then radar on vs off for every fusion model, latency per
stage, and how far the recomputed metrics are from each checkpoint's committed val_metrics.json. Every
model is scored over the classes it predicts, and its gains are compared with the published table of its
own head (TransHead: Table I, CenterHead: Table II). A zoo variant not trained yet is a row saying so,
with the command that trains it (`zoo.train_command`), never numbers.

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
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path

import torch

from lirafusion.config import DetectorConfig, FusionMode, GateMode, HeadKind
from lirafusion.data.nuscenes_frames import NuScenesFrames
from lirafusion.eval.breakdowns import DISTANCE_BANDS, Weather, band_name, breakdowns
from lirafusion.eval.config import DetectionConfig
from lirafusion.eval.official import eval_split_for
from lirafusion.eval.validation import ValidationResult, data_difference, max_difference
from lirafusion.model.checkpoint import load_checkpoint
from lirafusion.model.checkpoint_files import folder_checkpoint
from lirafusion.model.detector import apply_precision
from lirafusion.model.inputs import frames_to_batch
from lirafusion.model.predict import EVAL_BATCH_SIZE, predict
from lirafusion.paper_tables import (
    BASELINE_OF,
    MAIN_TABLE_BY_HEAD,
    PAPER,
    PAPER_CLASS_COLUMNS,
    TABLE_IV,
    TABLE_V,
    TABLE_VI,
    TABLE_VII,
    TABLE_VIII,
    PaperRow,
    PaperTable,
)
from lirafusion.run_files import VAL_METRICS_FILE
from lirafusion.sim.datasets import read_stamp
from lirafusion.zoo import (
    KNOWN_VARIANTS,
    Variant,
    checkpoint_dir,
    train_command,
    variant_for,
)

log = logging.getLogger(__name__)

# The paper's names of the two heads (docs/design.md §1 "Neck and heads"), in the report's order: the
# TransHead is its main head (Tables I, III-IX), the CenterHead has Table II only.
HEAD_NAMES: dict[HeadKind, str] = {HeadKind.TRANS: "TransHead", HeadKind.CENTER: "CenterHead"}
HEADS: tuple[str, ...] = tuple(HEAD_NAMES.values())
_HEAD_KINDS: dict[str, HeadKind] = {name: kind for kind, name in HEAD_NAMES.items()}
# The head of a variant entry in a JSON written before entries recorded it: every zoo model was a CenterHead then.
LEGACY_HEAD = HEAD_NAMES[HeadKind.CENTER]

TP_COLUMNS = (("trans_err", "mATE"), ("scale_err", "mASE"), ("orient_err", "mAOE"), ("vel_err", "mAVE"),
              ("attr_err", "mAAE"))
# The rows of the paper's ablations, per head: fusion stages (Table VII, channel-specific gates as the
# paper's default) and gate shape (Table VIII: middle fusion; full fusion is ours only).
CS, CC = GateMode.CHANNEL_SPECIFIC, GateMode.CHANNEL_CONSTANT
ABLATION_ROWS: tuple[tuple[FusionMode, GateMode], ...] = (
    (FusionMode.LO, CS), (FusionMode.EARLY, CS), (FusionMode.MIDDLE, CS), (FusionMode.FULL, CS))
GATE_ROWS: tuple[tuple[FusionMode, GateMode], ...] = (
    (FusionMode.MIDDLE, CC), (FusionMode.MIDDLE, CS), (FusionMode.FULL, CC), (FusionMode.FULL, CS))
# Our weather subsets under the paper's column names (Table VI).
WEATHER_COLUMNS: tuple[tuple[str, str], ...] = (("sunny", Weather.CLEAR.value), ("rainy", Weather.RAIN.value))

_ZOO: dict[str, Variant] = {v.name: v for v in KNOWN_VARIANTS}


def model_head(config: DetectorConfig) -> str:
    """The paper's name of a model's head, from its `DetectorConfig.head_kind`."""
    return HEAD_NAMES[config.head_kind]


def paper_method(variant: Variant) -> str | None:
    """The paper's name of a baseline variant's method, None for LiRaFusion's own rows. The zoo qualifies
    the TransHead EZFusion-LR* with its head (both heads have one); per head, the paper's name is the bare one."""
    if variant.baseline is None:
        return None
    return variant.baseline.removesuffix(f" ({HEAD_NAMES[variant.head]})")


def untrained_entry(variant: Variant) -> dict:
    """What the report says of a zoo variant without a checkpoint: its head, sensor and training command."""
    return {"head": HEAD_NAMES[variant.head], "sensor": "LR" if variant.fusion.uses_radar else "LO",
            "command": train_command(variant)}


def _missing(x) -> bool:
    return x is None or (isinstance(x, float) and math.isnan(x))


def _f(x, digits: int = 3) -> str:
    return "-" if _missing(x) else f"{x:.{digits}f}"


def _table(head: list[str], rows: list[list[str]]) -> str:
    return "\n".join(["| " + " | ".join(head) + " |", "|" + "---|" * len(head)] + ["| " + " | ".join(r) + " |" for r in rows])


def evaluate_variant(model, config, frames, tokens: list[str], radar_enabled: bool) -> dict:
    """Overall, distance and weather metrics over the classes the model predicts (as its validation)."""
    # No test-time augmentation for either head: Table I has none, TTA refuses the TransHead (docs/design.md
    # §1 "Neck and heads"), and the CenterHead rows are scored as its validation was.
    val_frames, preds = predict(model, frames, tokens, config.input, EVAL_BATCH_SIZE, radar_enabled=radar_enabled,
                                tta=False)
    return breakdowns(val_frames, preds, DetectionConfig.for_classes(config.classes)).to_dict()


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


def difference_to_committed(stem: Path, radar_on: dict) -> tuple[float | None, str | None]:
    """(largest difference between recomputed radar-on metrics and the committed val_metrics.json, why they
    were not compared): (None, None) without committed metrics, (None, reason) when those are of other data."""
    committed = stem.parent / VAL_METRICS_FILE
    if not committed.exists():
        return None, None
    metrics = ValidationResult.read(committed).metrics
    other = data_difference(radar_on["overall"], metrics)
    return (None, other) if other else (max_difference(radar_on["overall"], metrics), None)


def build_report(zoo: Path, dataroot: Path, version: str, previous: dict | None = None,
                 refresh: tuple[str, ...] = (), latency_threads: int = 2) -> tuple[str, dict]:
    """The report's Markdown and numbers; `previous` (an earlier report's JSON) supplies unchanged variants
    except those named in `refresh`. Accuracy runs with the current torch threads, latency with `latency_threads`."""
    known = [(v, checkpoint_dir(v, zoo)) for v in KNOWN_VARIANTS]
    present = [(v, d) for v, d in known if d is not None]
    if not present:
        raise FileNotFoundError(f"{zoo}: no zoo checkpoints (train them: see README, 'Model zoo')")
    split = eval_split_for(version)
    results: dict = {"dataroot": str(dataroot), "version": version, "split": split, "latency_threads": latency_threads,
                     "head": None, "variants": {}, "not_trained": {v.name: untrained_entry(v) for v, d in known if d is None}}
    for v, d in present:
        stem = folder_checkpoint(d)
        model, cfg = load_checkpoint(stem)  # once: the accuracy runs in fp32, then latency in fp32 and bf16
        if cfg.head_kind is not v.head:  # a folder copied in by hand: the checkpoint's own head decides its tables
            log.warning("report: %s holds a %s model, the zoo's %s is a %s one; reporting it as %s", d,
                        model_head(cfg), v.name, HEAD_NAMES[v.head], model_head(cfg))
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
        entry["head"] = model_head(cfg)
        entry["sensor"] = "LR" if v.fusion.uses_radar else "LO"
        entry["classes"] = list(cfg.classes)
        diff, other_data = difference_to_committed(stem, entry["radar_on"])
        entry["difference_to_committed"], entry["committed_other_data"] = diff, other_data
        eval_threads = torch.get_num_threads()
        torch.set_num_threads(latency_threads)
        try:
            entry["latency_ms"] = latency_ms(model, cfg, frames, tokens)
            apply_precision(model, "bf16")
            entry["latency_ms_bf16"] = latency_ms(model, cfg, frames, tokens)
        finally:
            torch.set_num_threads(eval_threads)
        results["variants"][v.name] = entry
    # The heads of the evaluated models ("CenterHead", "TransHead/CenterHead"); each entry's `head` is its own.
    results["head"] = "/".join(h for h in HEADS if any(e["head"] == h for e in results["variants"].values()))
    return render(results), results


def _pct(x, digits: int = 2) -> str:
    """A fraction in the paper's percent."""
    return "-" if _missing(x) else f"{100 * x:.{digits}f}"


def _pct_gain(x, base) -> str:
    """Ours in % with the gain over `base` in points, as the paper writes 74.14 (+0.28); no base: the value."""
    if _missing(x) or base is None or _missing(base):
        return _pct(x)
    return f"{_pct(x)} ({100 * (x - base):+.2f})"


def _published(row: PaperRow, column: str, digits: int = 2, base: PaperRow | None = None) -> str:
    """A published value (already in the paper's units), with its gain over `base`'s when given."""
    v = row.values.get(column)
    if v is None:
        return "-"
    return f"{v:.{digits}f}" if base is None else f"{v:.{digits}f} ({v - base.values[column]:+.{digits}f})"


def _paper_rows(table: PaperTable, columns: list[str], digits: list[int]) -> list[list[str]]:
    return [[f"*paper* {r.method}", r.sensor, *(_published(r, c, d) for c, d in zip(columns, digits))] for r in table.rows]


def _published_note(table: PaperTable) -> str:
    return f"*paper*: Table {table.number}, {table.caption}."


def _label(name: str) -> str:
    """A row's name: the variant's, after the paper's method name for its baselines (`FUTR3D-LR (futr3d_lr)`)."""
    v = _ZOO.get(name)
    method = None if v is None else paper_method(v)
    return name if method is None else f"{method} ({name})"


@dataclass(frozen=True)
class _Group:
    """One head's rows: its evaluated variants' entries and the zoo variants not trained yet, in the zoo's order."""

    head: str
    trained: dict[str, dict]
    untrained: dict[str, dict]  # name -> untrained_entry

    @property
    def names(self) -> list[str]:
        order = {name: i for i, name in enumerate(_ZOO)}
        return sorted([*self.trained, *self.untrained], key=lambda n: order.get(n, len(order)))

    @property
    def main(self) -> PaperTable:
        return MAIN_TABLE_BY_HEAD[self.head]

    def zoo_name(self, fusion: FusionMode, gate: GateMode) -> str:
        """This head's 10-class zoo variant of a fusion x gate (`trans_lo`, `lo`)."""
        return variant_for(fusion, gate, _HEAD_KINDS[self.head]).name

    @property
    def lo(self) -> str:
        return self.zoo_name(FusionMode.LO, CS)

    def untrained_row(self, name: str, n_values: int, command: bool = False) -> list[str]:
        """A row of a variant without a checkpoint: the command that trains it (in the main table; the other
        tables point there), its value cells empty."""
        e = self.untrained[name]
        note = f"not trained (command: `{e['command']}`)" if command else f"not trained (command: see Table {self.main.number})"
        return [_label(name), e["sensor"], note, *([""] * (n_values - 1))]


def _groups(results: dict) -> list[_Group]:
    """The heads with a row, TransHead first; a JSON without `not_trained` (older reports) has its models' heads only."""
    variants, untrained = results["variants"], results.get("not_trained") or {}
    groups = [_Group(h, {n: e for n, e in variants.items() if e.get("head", LEGACY_HEAD) == h},
                     {n: e for n, e in untrained.items() if e["head"] == h}) for h in HEADS]
    return [g for g in groups if g.trained or g.untrained]


def render(results: dict) -> str:
    variants = results["variants"]
    any_v = next(iter(variants.values()))
    groups = _groups(results)
    lines = [
        "# Results on the simulator's validation split",
        "",
        f"Generated by `python main.py report` on {datetime.now(timezone.utc):%Y-%m-%d %H:%M UTC} "
        f"({platform.processor() or platform.machine()}, {torch.get_num_threads()} threads); data "
        f"`{results['version']}` split `{results['split']}`, {any_v['num_frames']} keyframes. Every number of "
        "ours below is computed by that command from the committed checkpoints in `assets/zoo/`; nothing is "
        "typed in.",
        "",
        "The data is simulated: every number of ours is measured on the simulator's nuScenes-format scenes "
        "(`python main.py simulate`), not on nuScenes.",
        "",
        f"Tables are numbered and laid out as in {PAPER}; the rows marked *paper* quote its published nuScenes "
        f"val numbers (`lirafusion/paper_tables.py`). NDS, mAP and AP are in %, TP errors in the devkit's units. "
        "The models are grouped by head: the TransHead ones (the paper's main head) in Tables I and IV-VIII beside "
        "its TransHead rows, the CenterHead ones in Table II beside its Table II and in Tables IV-VIII beside its "
        "TransHead rows. A zoo variant not trained yet is a row saying so, with the command that trains it. Levels "
        "are not comparable (simulated data, small models, short training); gains over LiDAR-only are the "
        "comparison (last sections).",
        "",
    ]
    for g in groups:
        lines += _head_note(g)
        lines += _main_table(g)
        lines += _table_iv(g, results.get("latency_threads", "-"))
        lines += _table_v(g)
        lines += _table_vi(g)
        lines += _table_vii(g)
        lines += _table_viii(g)
    lines += ["## Sensor failure: radar on vs off (the same checkpoint fed no radar)", ""]
    rows = []
    for name, e in variants.items():
        if "radar_off" not in e:
            continue
        on, off = e["radar_on"]["overall"], e["radar_off"]["overall"]
        rows.append([name, _pct(on["nd_score"]), _pct(off["nd_score"]), _pct(on["mean_ap"]), _pct(off["mean_ap"]),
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
              "report's radar-on numbers and the checkpoint's `val_metrics.json` (written at the end of training; "
              "fractions, as there); `python main.py eval --checkpoint assets/zoo/<variant>` prints the same "
              "comparison.", ""]
    rows = [[name, e.get("evaluated", "-"), str(e.get("threads", "-")), _f(e["radar_on"]["overall"]["mean_ap"], 6),
             _f(e["radar_on"]["overall"]["nd_score"], 6),
             "not compared (other data)" if e.get("committed_other_data") else
             "-" if e.get("difference_to_committed") is None else f"{e['difference_to_committed']:.3g}"]
            for name, e in variants.items()]
    lines += [_table(["variant", "evaluated", "threads", "mAP", "NDS", "largest difference"], rows), ""]
    other = {name: e["committed_other_data"] for name, e in variants.items() if e.get("committed_other_data")}
    if other:
        lines += ["Not compared: the committed metrics were computed on other data than this report's "
                  "(" + "; ".join(f"{n}: {why}" for n, why in other.items()) + ").", ""]
    for g in groups:
        lines += _paper_comparison(g.trained, g.head)
    return "\n".join(lines)


def _head_note(g: _Group) -> list[str]:
    """Which published rows this head's tables quote."""
    if g.head == HEAD_NAMES[HeadKind.TRANS]:
        text = ("TransHead models (FUTR3D's head, the paper's main one): Table I and Tables IV-VIII, each beside the "
                "paper's TransHead rows.")
    else:
        text = (f"{g.head} models: Table {g.main.number} beside the paper's Table {g.main.number}; the paper reports "
                f"that head in Table {g.main.number} only, so Tables IV-VIII quote its TransHead rows.")
    return [text, ""]


def _main_table(g: _Group) -> list[str]:
    """Table I (TransHead) or II (CenterHead): NDS, mAP and AP per class in the paper's column order, with the
    published rows of the same head."""
    published = g.main
    scored = {c for e in g.trained.values() for c in e["classes"]} or set(published.rows[0].values)
    columns = [(c, abbr) for c, abbr in PAPER_CLASS_COLUMNS if c in scored]
    rows = []
    for name in g.names:
        if name in g.untrained:
            rows.append(g.untrained_row(name, 2 + len(columns), command=True))
            continue
        e = g.trained[name]
        o = e["radar_on"]["overall"]
        aps = o["mean_dist_aps"]
        rows.append([_label(name), e["sensor"], _pct(o["nd_score"]), _pct(o["mean_ap"]),
                     *(_pct(aps.get(c), 1) for c, _ in columns)])
    rows += _paper_rows(published, ["NDS", "mAP", *(c for c, _ in columns)], [2, 2, *(1 for _ in columns)])
    counts = sorted({len(e["classes"]) for e in g.trained.values()}) or [len(columns)]
    if len(counts) == 1:
        text = f"Each model is scored over the classes it predicts: mAP and NDS average over these {counts[0]}. "
    else:  # a 7-class model (CenterPoint-7) beside 10-class ones: '-' where it predicts no such class
        own = ", ".join(f"`{n}` {len(e['classes'])}" for n, e in g.trained.items() if len(e["classes"]) != len(columns))
        text = (f"Each model is scored over the classes it predicts: mAP and NDS average over these {len(columns)}, "
                f"or over its own ({own}). ")
    text += _published_note(published)
    n_paper = sum(c in published.rows[0].values for c, _ in columns)
    if n_paper not in counts or len(counts) > 1:
        text += f" Its NDS and mAP average over {n_paper} classes, ours over {' or '.join(map(str, counts))}."
    if _HEAD_KINDS[g.head] is HeadKind.CENTER:  # Table II's rows are with test-time augmentation (evaluate_variant)
        text += " Ours are without TTA."
    return [f"## Table {published.number}: NDS, mAP and AP per class ({g.head}, {len(columns)} classes)", "", text, "",
            _table(["Method", "Sensor", "NDS", "mAP", *(abbr for _, abbr in columns)], rows), ""]


def _table_iv(g: _Group, latency_threads) -> list[str]:
    def fps(ms) -> str:
        return "-" if _missing(ms) else f"{1000 / ms:.1f}"

    tp = [c for _, c in TP_COLUMNS]
    rows = []
    for name in g.names:
        if name in g.untrained:
            rows.append(g.untrained_row(name, 1 + len(tp)))
            continue
        e = g.trained[name]
        o = e["radar_on"]["overall"]
        runtime = f"{fps(e['latency_ms'].get('total'))} / {fps(e.get('latency_ms_bf16', {}).get('total'))}"
        rows.append([_label(name), e["sensor"], runtime, *(_f(o["tp_errors"][k]) for k, _ in TP_COLUMNS)])
    rows += [[f"*paper* {r.method}", r.sensor, f"{r.values['FPS']:.1f} (RTX A6000)", *(_published(r, c, 3) for c in tp)]
             for r in TABLE_IV.rows]
    return [f"## Table IV: runtime and TP errors ({g.head})", "",
            f"Runtime here: frames per second, fp32 / bf16, batch 1 on this machine's CPU ({latency_threads} threads; "
            f"the latency section below). {_published_note(TABLE_IV)}", "",
            _table(["Method", "Sensor", "Runtime (FPS)", *tp], rows), ""]


def _gain_rows(g: _Group, breakdown: str, cells: list[tuple[str, str]]) -> list[list]:
    """One row per variant: its radar-on value of each (group, metric) cell of a breakdown
    ("by_distance", "by_weather"), with the gain over the head's LiDAR-only model (Tables V and VI)."""
    base = g.trained.get(g.lo)
    rows = []
    for name in g.names:
        if name in g.untrained:
            rows.append(g.untrained_row(name, len(cells)))
            continue
        e = g.trained[name]
        got = e["radar_on"][breakdown]
        # A gain only over the same classes: a 7-class mean against a 10-class one says nothing of the radar.
        comparable = base is not None and name != g.lo and base.get("classes") == e.get("classes")
        ref = base["radar_on"][breakdown] if comparable else None
        rows.append([_label(name), e["sensor"], *(_pct_gain(got.get(group, {}).get(metric),
                                                            None if ref is None else ref.get(group, {}).get(metric))
                                                  for group, metric in cells)])
    return rows


def _paper_gain_rows(table: PaperTable, columns: list[str]) -> list[list]:
    """The paper's rows of a breakdown table, each with its gain over the table's first (LiDAR-only) row."""
    lo_row = table.rows[0]
    return [[f"*paper* {r.method}", r.sensor, *(_published(r, c, 2, None if r is lo_row else lo_row) for c in columns)]
            for r in table.rows]


def _table_v(g: _Group) -> list[str]:
    bands = [band_name(a, b) for a, b in DISTANCE_BANDS]
    rows = _gain_rows(g, "by_distance", [(b, "mean_ap") for b in bands])
    columns = [f"[{a:g},{b:g}] m" for a, b in DISTANCE_BANDS]  # the paper's band names
    rows += _paper_gain_rows(TABLE_V, columns)
    return [f"## Table V: mAP by object distance from the ego ({g.head})", "",
            f"In parentheses: the gain over LiDAR-only (`{g.lo}`; the paper's FUTR3D-LO) in points. A class with no "
            f"GT in a band is left out of that band's mean. {_published_note(TABLE_V)}", "",
            _table(["Method", "Sensor", *columns], rows), ""]


def _table_vi(g: _Group) -> list[str]:
    keys = [(metric, key, paper, weather) for metric, key in (("NDS", "nd_score"), ("mAP", "mean_ap"))
            for paper, weather in WEATHER_COLUMNS]
    rows = _gain_rows(g, "by_weather", [(weather, key) for _, key, _, weather in keys])
    columns = [f"{metric} {paper}" for metric, _, paper, _ in keys]
    rows += _paper_gain_rows(TABLE_VI, columns)
    return [f"## Table VI: by weather ({g.head})", "",
            "Sunny: frames whose scene description does not mention rain; rainy: those that do. In parentheses: "
            f"the gain over LiDAR-only (`{g.lo}`) in points. {_published_note(TABLE_VI)}", "",
            _table(["Method", "Sensor", *columns], rows), ""]


def _ablation_names(g: _Group, rows: tuple[tuple[FusionMode, GateMode], ...]) -> list[str]:
    """This head's variants of an ablation's rows that the report has (evaluated or not trained)."""
    names = [g.zoo_name(f, gate) for f, gate in rows]
    return [n for n in names if n in g.trained or n in g.untrained]


def _table_vii(g: _Group) -> list[str]:
    present = _ablation_names(g, ABLATION_ROWS)
    if not present:
        return []
    rows = []
    for name in present:
        if name in g.untrained:
            rows.append(g.untrained_row(name, 4))
            continue
        e = g.trained[name]
        o = e["radar_on"]["overall"]
        rows.append([_label(name), e["sensor"], _pct(o["nd_score"]), _pct(o["mean_ap"]), _f(o["tp_errors"]["vel_err"]),
                     _pct(o["mean_dist_aps"].get("car"), 1)])
    rows += _paper_rows(TABLE_VII, ["NDS", "mAP", "mAVE", "car"], [2, 2, 3, 1])
    lo, early, middle, full = (g.zoo_name(f, gate) for f, gate in ABLATION_ROWS)
    return [f"## Table VII: ablation of the fusion modules ({g.head})", "",
            f"`{lo}`: LiDAR only; `{early}`: joint voxel encoder; `{middle}`: gated BEV fusion; `{full}`: both "
            f"(LiRaFusion). AP car in the last column. {_published_note(TABLE_VII)}", "",
            _table(["Method", "Sensor", "NDS", "mAP", "mAVE", "AP car"], rows), ""]


def _table_viii(g: _Group) -> list[str]:
    present = _ablation_names(g, GATE_ROWS)
    if not present:
        return []
    rows = []
    for name in present:
        if name in g.untrained:
            rows.append(g.untrained_row(name, 2))
            continue
        o = g.trained[name]["radar_on"]["overall"]
        rows.append([_label(name), g.trained[name]["sensor"], _pct(o["nd_score"]), _pct(o["mean_ap"])])
    rows += _paper_rows(TABLE_VIII, ["NDS", "mAP"], [2, 2])
    full_cc, full_cs = (g.zoo_name(f, gate) for f, gate in GATE_ROWS[2:])
    return [f"## Table VIII: gated network design ({g.head})", "",
            "`_cc`: channel-constant gates (one per BEV cell), `_cs`: channel-specific (one per channel and cell). "
            f"The paper compares them with middle fusion only; `{full_cc}` / `{full_cs}` are the same pair with early "
            f"fusion on (ours only). {_published_note(TABLE_VIII)}", "",
            _table(["Method", "Sensor", "NDS", "mAP"], rows), ""]


def _paper_comparison(variants: dict, head: str) -> list[str]:
    """Gains over the head's LiDAR-only model here next to the published gain of the same head (points of
    NDS / mAP); `variants` are that head's."""
    lo_name = variant_for(FusionMode.LO, CS, _HEAD_KINDS[head]).name
    if lo_name not in variants:
        return []
    table = MAIN_TABLE_BY_HEAD[head]
    lo, full = table.row(BASELINE_OF[table.number]), table.row("LiRaFusion")
    base = variants[lo_name]
    gain = (full.values["NDS"] - lo.values["NDS"], full.values["mAP"] - lo.values["mAP"])
    lines = [f"## Gain over LiDAR-only, here and in the published numbers of the same head ({head})", "",
             f"Published ({PAPER}, Table {table.number}: {table.caption}): {full.method} {full.values['NDS']:.2f} NDS / "
             f"{full.values['mAP']:.2f} mAP vs {lo.method} {lo.values['NDS']:.2f} / {lo.values['mAP']:.2f}: "
             f"{gain[0]:+.2f} NDS, {gain[1]:+.2f} mAP points. Here, in points, over `{lo_name}`:", ""]
    rows, skipped = [], []
    for name, e in variants.items():
        if name == lo_name:
            continue
        if e.get("classes") != base.get("classes"):  # another class set: its mean is not the radar's gain
            skipped.append(name)
            continue
        o, b = e["radar_on"]["overall"], base["radar_on"]["overall"]
        rows.append([_label(name), f"{100 * (o['nd_score'] - b['nd_score']):+.2f}",
                     f"{100 * (o['mean_ap'] - b['mean_ap']):+.2f}"])
    lines += [_table(["variant", "NDS gain", "mAP gain"], rows), ""]
    if skipped:
        lines += [f"Not compared: {', '.join(f'`{n}`' for n in skipped)} (scored over other classes than `{lo_name}`).", ""]
    return lines
