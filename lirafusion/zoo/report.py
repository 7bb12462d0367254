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
with the command that trains it (`zoo.schedule.train_command`), never numbers.

Evaluating a variant runs it twice over the validation split (radar on and off); a variant whose
checkpoint and dataset are unchanged since the previous report (same fingerprint in the JSON beside
it) keeps its accuracy numbers, so adding one model re-evaluates one model. Latency is measured anew
every time (it depends on the machine's load); `--fresh` recomputes every variant, `--fresh NAME ...` those named.

Radar Doppler read-out (a post-process not in the paper, `lirafusion/model/radar_velocity.py`): every
CenterHead seed's radar-on predictions are also scored with their velocity read from the radar's Doppler
(`doppler_readout` in its seed entry: the overall metrics and the boxes decided), cached with the seed's
accuracy numbers; it has its own section and enters no other table.

Seeds: a variant may be committed with several training seeds (`zoo.store.seed_dirs`: its folder is seed 0, the
model the app toggles; `seed<k>/` the others). Every seed is evaluated (and cached by its own fingerprint);
latency is measured for seed 0 only. In the JSON a variant's entry is seed 0's, as before, plus `seeds`:
seed ("0", "1", ...) -> that seed's accuracy entry (radar_on, radar_off, num_frames, evaluated, threads,
fingerprint, folder, difference_to_committed, committed_other_data). Every value cell of ours is the mean
± sample std over the seeds (`lirafusion/eval/seed_stats.py`), a gain's ± is the combined spread std + std of
its base; "What the seeds say" checks the paper's orderings with `seed_stats.separable`, and
`write_nds_chart` draws NDS per variant with its seeds beside the published NDS.

The pilot (issue 23's open choices: the lite shape, K, the velocity code weight, CBGS) and the from-scratch
check are read, not evaluated: each pilot's committed record (assets/pilot/<name>/, landed by `main.py queue`)
beside the committed val_metrics.json of the zoo run it is read against, its Δ against that variant's seed std
once the zoo holds two or more of its seeds (`pilot_results`, in RESULTS.json's `pilot`; `render_pilot`). A
pilot not landed is a row with its queue line (`schedule.PILOT_RUNS`); a damaged record stops the report before
its evaluation, naming the file.
"""

from __future__ import annotations

import hashlib
import io
import json
import logging
import math
import os
import platform
import shlex
import statistics
import zlib
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path

import torch

# Figure, not pyplot: no global figure state, no GUI backend.
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.lines import Line2D

from lirafusion.config import CODE_WEIGHTS, DetectorConfig, FusionMode, GateMode, HeadKind
from lirafusion.data.nuscenes_frames import NuScenesFrames
from lirafusion.eval.breakdowns import DISTANCE_BANDS, Weather, band_name, breakdowns
from lirafusion.eval.config import DetectionConfig
from lirafusion.eval.detection_metrics import compute_metrics
from lirafusion.eval.eval_set import build_eval_set
from lirafusion.eval.official import eval_split_for
from lirafusion.eval.seed_stats import (
    Claim,
    Spread,
    Verdict,
    claim,
    format_gain,
    format_spread,
)
from lirafusion.errors import DataFileError, LiraFusionError
from lirafusion.eval.validation import ValidationResult, data_difference, max_difference, read_history
from lirafusion.files import JSON_CAP, WEIGHTS_CAP, atomic_write_bytes, decode_text, read_input, read_json
from lirafusion.model.checkpoint import load_checkpoint
from lirafusion.model.checkpoint_files import folder_checkpoint, read_checkpoint_config
from lirafusion.model.detector import apply_precision
from lirafusion.model.inputs import frames_to_batch
from lirafusion.model.predict import EVAL_BATCH_SIZE, predict
from lirafusion.model.radar_velocity import read_out_predictions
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
from lirafusion.run_files import HISTORY_FILE, RUN_CONFIG, RUN_LOG, VAL_HISTORY_FILE, VAL_METRICS_FILE
from lirafusion.data.stamp import read_stamp
from lirafusion.zoo import costs, queue, schedule
from lirafusion.zoo.schedule import ProtocolRun, Stage, train_command
from lirafusion.zoo.store import SEED_PREFIX, seed_dirs
from lirafusion.zoo.variants import KNOWN_VARIANTS, Variant, variant_for, variant_of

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


# A seed entry's field: its radar-on predictions scored with the radar Doppler read-out (CenterHead seeds).
READOUT = "doppler_readout"


def wants_readout(config: DetectorConfig) -> bool:
    """The read-out section's models: the CenterHead ones (Table II's), LiDAR-only included (it reads the
    frames' radar, not the model)."""
    return config.head_kind is HeadKind.CENTER


def evaluate_variant(model, config, frames, tokens: list[str], radar_enabled: bool) -> dict:
    """Overall, distance and weather metrics over the classes the model predicts (as its validation). The
    radar-on run of a CenterHead model also scores the same predictions with the Doppler read-out, under
    READOUT (`build_report` moves it into the seed entry): one forward pass for both."""
    val_frames, preds = _predict_val(model, config, frames, tokens, radar_enabled)
    out = breakdowns(val_frames, preds, DetectionConfig.for_classes(config.classes)).to_dict()
    if radar_enabled and wants_readout(config):
        out[READOUT] = readout_metrics(val_frames, preds, config)
    return out


def _predict_val(model, config, frames, tokens: list[str], radar_enabled: bool):
    """The report's forward passes. No test-time augmentation for either head: Table I has none, TTA refuses
    the TransHead (docs/design.md §1 "Neck and heads"), and the CenterHead rows are scored as its validation was."""
    return predict(model, frames, tokens, config.input, EVAL_BATCH_SIZE, radar_enabled=radar_enabled, tta=False)


def readout_metrics(val_frames, preds, config) -> dict:
    """The overall metrics of `preds` with the radar Doppler read-out applied, and its box counts."""
    read, count = read_out_predictions(val_frames, preds)
    scored = DetectionConfig.for_classes(config.classes)
    return {"overall": compute_metrics(build_eval_set(val_frames, read, scored), scored).to_dict(), **count.to_dict()}


def evaluate_readout(model, config, frames, tokens: list[str]) -> dict:
    """The read-out of a seed whose accuracy numbers are cached without it (a report before the read-out)."""
    return readout_metrics(*_predict_val(model, config, frames, tokens, True), config)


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
    for suffix, cap in ((".safetensors", WEIGHTS_CAP), (".json", JSON_CAP)):
        h.update(read_input(stem.with_suffix(suffix), f"checkpoint {suffix[1:]} half", cap))
    stamp = read_stamp(dataroot)
    # A dataset the simulator did not write has no stamp: its table folder's modification times stand in.
    h.update(json.dumps(stamp, sort_keys=True).encode() if stamp is not None else
             str(sorted((p.name, p.stat().st_mtime_ns) for p in Path(dataroot).glob("v1.0-*/*.json"))).encode())
    h.update(split.encode())
    return h.hexdigest()


def difference_to_committed(stem: Path, radar_on: dict) -> tuple[float | None, str | None]:
    """(largest difference between recomputed radar-on metrics and the committed val_metrics.json, why they
    were not compared): (None, None) without committed metrics, (None, reason) when those are of other data.
    Raises DataFileError naming the file when it is damaged (`build_report` skips that comparison)."""
    committed = stem.parent / VAL_METRICS_FILE
    if not committed.exists():
        return None, None
    try:
        metrics = ValidationResult.read(committed).metrics
        other = data_difference(radar_on["overall"], metrics)
        return (None, other) if other else (max_difference(radar_on["overall"], metrics), None)
    except DataFileError:
        raise
    except (KeyError, TypeError, ValueError, AttributeError) as e:  # valid JSON, not metrics of ours
        raise DataFileError(committed, f"committed metrics are damaged ({type(e).__name__}: {e})") from None


# What goes wrong with one zoo file (a checkpoint half, a committed metrics file) and is reported as a skip,
# not a crash: the other variants and seeds are still evaluated (docs/design.md §4 "Failing cleanly").
SKIPPABLE = (LiraFusionError, OSError, ValueError)


# What a seed's accuracy entry holds (the fields kept from an earlier report when its fingerprint matches).
_CACHED_FIELDS = ("radar_on", "radar_off", READOUT, "num_frames", "evaluated", "threads")


FRESH_HINT = "; run `main.py report --fresh` to evaluate every variant anew (it rewrites this file)"


def check_previous(doc, path: Path) -> dict:
    """An earlier report's JSON as `build_report` reads it (`previous`), checked for shape before any work: a
    variant entry and each of its seeds' entries an object, their cached numbers of the right kinds. Raises
    DataFileError naming the file, the first wrong field and the flag that starts afresh."""
    def bad(where: str, what: str) -> DataFileError:
        return DataFileError(path, f"not a report's JSON: {where} is not {what}{FRESH_HINT}")

    if not isinstance(doc, dict):
        raise bad("the document", "an object")
    variants = doc.get("variants", {})
    if not isinstance(variants, dict):
        raise bad("variants", "an object")
    for name, e in variants.items():
        if not isinstance(e, dict):
            raise bad(f"variants.{name}", "an object")
        seeds = e.get("seeds")
        if seeds is not None and not (isinstance(seeds, dict) and all(isinstance(k, str) and k.isdigit() for k in seeds)):
            raise bad(f"variants.{name}.seeds", "an object keyed by seed numbers")
        for where, s in [(f"variants.{name}", e), *((f"variants.{name}.seeds.{k}", x) for k, x in (seeds or {}).items())]:
            _check_seed_entry(s, where, bad)
    return doc


def _check_seed_entry(s, where: str, bad) -> None:
    if not isinstance(s, dict):
        raise bad(where, "an object")
    kinds = {"fingerprint": (str,), "evaluated": (str,), "num_frames": (int,), "threads": (int,)}
    for k, types in kinds.items():
        if k in s and (not isinstance(s[k], types) or isinstance(s[k], bool)):
            raise bad(f"{where}.{k}", f"a {types[0].__name__}")
    for k in ("radar_on", "radar_off"):
        if k not in s:
            continue
        m = s[k]
        if not isinstance(m, dict) or not isinstance(m.get("overall"), dict):
            raise bad(f"{where}.{k}", "an object with the `overall` metrics")
        for metric in ("nd_score", "mean_ap"):
            v = m["overall"].get(metric)
            if v is not None and (not isinstance(v, (int, float)) or isinstance(v, bool)):
                raise bad(f"{where}.{k}.overall.{metric}", "a number")
        for group in ("by_distance", "by_weather"):
            if group in m and not (isinstance(m[group], dict) and all(isinstance(x, dict) for x in m[group].values())):
                raise bad(f"{where}.{k}.{group}", "an object of metrics objects")
    if READOUT in s:
        r = s[READOUT]
        if not isinstance(r, dict) or not isinstance(r.get("overall"), dict):
            raise bad(f"{where}.{READOUT}", "an object with the `overall` metrics")
        for k in ("boxes", "decided", "flipped"):
            if not isinstance(r.get(k), int) or isinstance(r.get(k), bool):
                raise bad(f"{where}.{READOUT}.{k}", "an int")


def _previous_seed(old: dict | None, seed: int) -> dict | None:
    """A seed's entry in an earlier report's variant entry; one written before seeds is seed 0's."""
    if old is None:
        return None
    if "seeds" not in old:
        return old if seed == 0 else None
    return (old.get("seeds") or {}).get(str(seed))


def _one_line(e: BaseException) -> str:
    return (str(e).splitlines() or [type(e).__name__])[0]


def _display(d: Path, zoo: Path) -> str:
    """A seed folder as the report names it: relative to the zoo when inside it."""
    return d.relative_to(zoo).as_posix() if d.is_relative_to(zoo) else str(d)


def build_report(zoo: Path, dataroot: Path, version: str, previous: dict | None = None,
                 refresh: tuple[str, ...] = (), latency_threads: int = 2, chart: str | None = None,
                 convergence: str | None = None, pilot_dir: Path | None = None,
                 locks: Path | None = None) -> tuple[str, dict]:
    """The report's Markdown and numbers; `previous` (an earlier report's JSON) supplies unchanged seeds of
    variants except those named in `refresh`. Accuracy runs with the current torch threads, latency (seed 0
    only) with `latency_threads`. `chart` / `convergence`: the figures' links for `render`. `pilot_dir`: the
    pilot's committed records (default: `pilot/` beside the zoo), `locks`: where the queue records their
    pauses (None: none taken out of their epoch times); read before any evaluation (`pilot_results`)."""
    pilot = pilot_results(zoo, Path(zoo).parent / "pilot" if pilot_dir is None else pilot_dir, locks)
    known = [(v, seed_dirs(v, zoo)) for v in KNOWN_VARIANTS]
    for v, dirs in known:
        if dirs and 0 not in dirs:  # seed 0 is the app's model and the entry's top level: without it, no row
            log.warning("report: %s has seeds %s but no seed-0 checkpoint in %s; not reported", v.name,
                        sorted(dirs), Path(zoo) / v.name)
    present = [(v, dirs) for v, dirs in known if 0 in dirs]
    if not present:
        raise FileNotFoundError(f"{zoo}: no zoo checkpoints (train them: see README, 'Model zoo')")
    split = eval_split_for(version)
    results: dict = {"dataroot": str(dataroot), "version": version, "split": split, "latency_threads": latency_threads,
                     "head": None, "variants": {},
                     "not_trained": {v.name: untrained_entry(v) for v, dirs in known if 0 not in dirs},
                     "skipped": [], "pilot": pilot}
    frames_for: dict = {}  # one loader per input config: every seed of a variant reads the same frames

    def frames_of(cfg: DetectorConfig) -> NuScenesFrames:
        if cfg.input not in frames_for:
            frames_for[cfg.input] = NuScenesFrames.for_inputs(dataroot, version, cfg.input)
        return frames_for[cfg.input]

    def skip(what: Path | str, problem: str) -> None:
        log.warning("report: %s: %s; skipped, the rest is reported", what, problem)
        results["skipped"].append(f"{what}: {problem}")

    for v, dirs in present:
        old_variant = ((previous or {}).get("variants") or {}).get(v.name)
        seeds: dict[str, dict] = {}
        entry: dict = {}
        base_cfg: DetectorConfig | None = None
        for seed, d in dirs.items():
            stem = folder_checkpoint(d)
            if stem is None:  # removed since
                continue
            model = None
            try:
                if seed == 0:
                    model, cfg = load_checkpoint(stem)  # once: the accuracy runs in fp32, then latency in fp32 and bf16
                    base_cfg = cfg
                    if cfg.head_kind is not v.head:  # a folder copied in by hand: the checkpoint's own head decides its tables
                        log.warning("report: %s holds a %s model, the zoo's %s is a %s one; reporting it as %s", d,
                                    model_head(cfg), v.name, HEAD_NAMES[v.head], model_head(cfg))
                else:
                    cfg = read_checkpoint_config(stem)  # the weights only when the seed is evaluated anew
                key = fingerprint(stem, Path(dataroot), split)
            except SKIPPABLE as e:
                skip(d, f"unreadable checkpoint ({_one_line(e)})")
                if seed == 0:  # no seed 0, no row: the variant is listed as not reported, with why
                    results["not_trained"][v.name] = {**untrained_entry(v), "problem": f"{_display(d, zoo)}: {_one_line(e)}"}
                    break
                continue
            if seed != 0:
                assert base_cfg is not None
                # Only seeds of the same model pool (`variant_of`: preset, head, fusion, gate, classes): a mean over
                # different models would describe neither.
                if variant_of(cfg) != variant_of(base_cfg):
                    log.warning("report: %s is %s, %s's seed 0 is %s; left out of its seeds", d,
                                variant_of(cfg).describe(), v.name, variant_of(base_cfg).describe())
                    continue
            frames = frames_of(cfg)
            tokens = frames.sample_tokens(frames.split_scene_names(split))
            old = _previous_seed(old_variant, seed)
            cached = old is not None and old.get("fingerprint") == key and v.name not in refresh
            if cached:
                log.info("report: %s seed %d unchanged since the previous report; keeping its accuracy numbers",
                         v.name, seed)
                got = {k: old[k] for k in _CACHED_FIELDS if k in old}
            if model is None and (not cached or (wants_readout(cfg) and READOUT not in got)):
                try:
                    model, _ = load_checkpoint(stem)
                except SKIPPABLE as e:
                    skip(d, f"unreadable checkpoint ({_one_line(e)})")
                    continue
            if not cached:
                log.info("report: %s seed %d over %d %s frames", v.name, seed, len(tokens), split)
                got = {"radar_on": evaluate_variant(model, cfg, frames, tokens, True), "num_frames": len(tokens),
                       "evaluated": f"{datetime.now(UTC):%Y-%m-%d %H:%M UTC}", "threads": torch.get_num_threads()}
                if READOUT in got["radar_on"]:
                    got[READOUT] = got["radar_on"].pop(READOUT)
                if v.fusion.uses_radar:
                    got["radar_off"] = evaluate_variant(model, cfg, frames, tokens, False)
            if wants_readout(cfg) and READOUT not in got:  # cached before the read-out existed: it alone is run
                log.info("report: %s seed %d: the radar Doppler read-out over %d %s frames", v.name, seed, len(tokens), split)
                got[READOUT] = evaluate_readout(model, cfg, frames, tokens)
            got["fingerprint"] = key
            got["folder"] = _display(d, zoo)
            try:
                got["difference_to_committed"], got["committed_other_data"] = difference_to_committed(stem, got["radar_on"])
            except DataFileError as e:  # the seed's own numbers stand; only the comparison is lost
                skip(e.path, f"{e.problem}; its seed is reported without the comparison")
                got["difference_to_committed"], got["committed_other_data"] = None, None
                got["committed_unreadable"] = e.problem
            seeds[str(seed)] = got
            if seed == 0:
                entry = {**got, "head": model_head(cfg), "sensor": "LR" if v.fusion.uses_radar else "LO",
                         "classes": list(cfg.classes)}
                eval_threads = torch.get_num_threads()
                torch.set_num_threads(latency_threads)
                try:  # seed 0 only: the seeds share an architecture, so one latency per variant
                    assert model is not None
                    entry["latency_ms"] = latency_ms(model, cfg, frames, tokens)
                    apply_precision(model, "bf16")
                    entry["latency_ms_bf16"] = latency_ms(model, cfg, frames, tokens)
                    entry["latency_load"] = round(os.getloadavg()[0], 2)  # beside the figures: a busy machine inflates them
                finally:
                    torch.set_num_threads(eval_threads)
        if "0" not in seeds:
            continue
        entry["seeds"] = seeds
        results["variants"][v.name] = entry
    if not results["variants"]:
        raise LiraFusionError(f"{zoo}: no zoo checkpoint could be read: " + "; ".join(results["skipped"]))
    # The heads of the evaluated models ("CenterHead", "TransHead/CenterHead"); each entry's `head` is its own.
    results["head"] = "/".join(h for h in HEADS if any(e["head"] == h for e in results["variants"].values()))
    return render(results, chart=chart, convergence=convergence), results


# ----- over seeds: a variant entry's seeds, and one metric's spread over them -----

# Paths into a seed's entry.
ON = ("radar_on", "overall")
NDS, MAP = (*ON, "nd_score"), (*ON, "mean_ap")
SEEDS_COLUMN = "Seeds"


def seed_entries(e: dict) -> list[dict]:
    """A variant entry's per-seed accuracy entries in seed order; an entry without `seeds` (a report written
    before seeds, a hand-made one) is its one seed."""
    seeds = e.get("seeds")
    if not seeds:
        return [e]
    return [seeds[k] for k in sorted(seeds, key=int)]


def _dig(d, path: tuple[str, ...]):
    for k in path:
        if not isinstance(d, dict) or k not in d:
            return None
        d = d[k]
    return d


def over_seeds(e: dict, path: tuple[str, ...]) -> Spread | None:
    """One metric of a variant over its seeds (None where no seed has it: a class with no GT in a band)."""
    return Spread.of(_dig(s, path) for s in seed_entries(e))


def _paired(e: dict, minuend: tuple[str, ...], subtrahend: tuple[str, ...]) -> Spread | None:
    """Per seed, one metric minus another of the same checkpoint (rain − clear, far − near): paired within a
    seed, so the subset difference is not blurred by the spread between seeds."""
    diffs = []
    for s in seed_entries(e):
        a, b = _dig(s, minuend), _dig(s, subtrahend)
        if not (_missing(a) or _missing(b)):
            diffs.append(a - b)
    return Spread.of(diffs)


def _cell(e: dict, path: tuple[str, ...], digits: int = 2, scale: float = 100.0) -> str:
    """Mean ± std over the seeds (the row's Seeds column counts them), in the paper's percent by default."""
    return format_spread(over_seeds(e, path), scale, digits, count=False)


def _n_seeds(e: dict) -> str:
    return str(len(seed_entries(e)))


def _seeds_phrase(e: dict) -> str:
    n = len(seed_entries(e))
    return f"{n} seed" if n == 1 else f"{n} seeds"


def _published(row: PaperRow, column: str, digits: int = 2, base: PaperRow | None = None) -> str:
    """A published value (already in the paper's units), with its gain over `base`'s when given."""
    v = row.values.get(column)
    if v is None:
        return "-"
    return f"{v:.{digits}f}" if base is None else f"{v:.{digits}f} ({v - base.values[column]:+.{digits}f})"


def _paper_rows(table: PaperTable, columns: list[str], digits: list[int]) -> list[list[str]]:
    return [[f"*paper* {r.method}", r.sensor, *(_published(r, c, d) for c, d in zip(columns, digits)), ""]
            for r in table.rows]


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
        tables point there), its value cells and Seeds column empty."""
        e = self.untrained[name]
        if e.get("problem"):  # committed, but its seed-0 checkpoint could not be read (see "Skipped")
            note = f"not reported: {e['problem']}" if command else f"not reported (see Table {self.main.number})"
        else:
            note = f"not trained (command: `{e['command']}`)" if command else f"not trained (command: see Table {self.main.number})"
        return [_label(name), e["sensor"], note, *([""] * (n_values - 1)), ""]


def _groups(results: dict) -> list[_Group]:
    """The heads with a row, TransHead first; a JSON without `not_trained` (older reports) has its models' heads only."""
    variants, untrained = results["variants"], results.get("not_trained") or {}
    groups = [_Group(h, {n: e for n, e in variants.items() if e.get("head", LEGACY_HEAD) == h},
                     {n: e for n, e in untrained.items() if e["head"] == h}) for h in HEADS]
    return [g for g in groups if g.trained or g.untrained]


SEEDS_NOTE = ("Each value of ours is the mean ± sample standard deviation (ddof = 1) over the variant's training "
              "seeds, the Seeds column their count (`assets/zoo/<variant>/` is seed 0, the model the app toggles; "
              "`seed<k>/` the others); a value without ± is one seed's. A gain's ± is the combined spread, the "
              "variant's std + its base's (both need two or more seeds).")
COMBINED_SPREAD_RULE = ("An ordering a > b holds only when both have at least two seeds and the difference of their "
                        "means exceeds the combined spread, std_a + std_b (each the sample standard deviation over "
                        "that variant's seeds, ddof = 1): `lirafusion/eval/seed_stats.py`, `separable`. ± after a "
                        "difference is that combined spread. A claim with a margin (by ≥ m points) holds when "
                        "the difference minus the margin exceeds it; its sentence also says whether the difference reaches "
                        "the margin and is itself separable from none, the weaker reading. A variant with one seed is \"not separable here "
                        "(1 seed)\", one without a checkpoint \"not trained\": never a claim.")


def render(results: dict, chart: str | None = None, convergence: str | None = None) -> str:
    """The report's Markdown; `chart` links the NDS-over-seeds figure (`write_nds_chart`), `convergence` the
    convergence study's, each relative to the report (None: not linked)."""
    variants = results["variants"]
    any_v = next(iter(variants.values()))
    groups = _groups(results)
    lines = [
        "# Results on the simulator's validation split",
        "",
        (f"Generated by `python main.py report` on {datetime.now(UTC):%Y-%m-%d %H:%M UTC} "
         f"({platform.processor() or platform.machine()}, {torch.get_num_threads()} threads); data "
         f"`{results['version']}` split `{results['split']}`, {any_v['num_frames']} keyframes. Every number of "
         "ours below is computed by that command from the committed checkpoints in `assets/zoo/`; nothing is "
         "typed in."),
        "",
        ("The data is simulated: every number of ours is measured on the simulator's nuScenes-format scenes "
         "(`python main.py simulate`), not on nuScenes."),
        "",
        (f"Tables are numbered and laid out as in {PAPER}; the rows marked *paper* quote its published nuScenes "
         f"val numbers (`lirafusion/paper_tables.py`). NDS, mAP and AP are in %, TP errors in the devkit's units. "
         "The models are grouped by head: the TransHead ones (the paper's main head) in Tables I and IV-VIII beside "
         "its TransHead rows, the CenterHead ones in Table II beside its Table II and in Tables IV-VIII beside its "
         "TransHead rows. A zoo variant not trained yet is a row saying so, with the command that trains it. Levels "
         "are not comparable (simulated data, small models, short training); gains over LiDAR-only are the "
         "comparison (last sections), and \"What the seeds say\" checks the paper's orderings against the spread "
         "over training seeds."),
        "",
        SEEDS_NOTE,
        "",
    ]
    if results.get("skipped"):
        lines += ["**Skipped** (each named in the log too; the rest is reported): "
                  + "; ".join(f"`{s}`" for s in results["skipped"]) + ".", ""]
    for g in groups:
        lines += _head_note(g)
        lines += _main_table(g)
        lines += _table_iv(g, results.get("latency_threads", "-"))
        lines += _table_v(g)
        lines += _table_vi(g)
        lines += _table_vii(g)
        lines += _table_viii(g)
    lines += ["## Sensor failure: radar on vs off (the same checkpoint fed no radar)", ""]
    off = ("radar_off", "overall")
    rows = [[name, _cell(e, NDS), _cell(e, (*off, "nd_score")), _cell(e, MAP), _cell(e, (*off, "mean_ap")),
             _cell(e, (*ON, "tp_errors", "vel_err"), 3, 1.0), _cell(e, (*off, "tp_errors", "vel_err"), 3, 1.0),
             _n_seeds(e)]
            for name, e in variants.items() if "radar_off" in e]
    lines += [_table(["variant", "NDS on", "NDS off", "mAP on", "mAP off", "mAVE on", "mAVE off", SEEDS_COLUMN], rows),
              ""]
    lines += readout_section(variants)
    lines += [f"## Latency per frame (ms, median of 20 validation frames, batch 1, {results.get('latency_threads', '-')} threads)",
              "",
              ("Stages in fp32; `bf16` is the end-to-end time with bf16 sparse features, bf16 autocast and "
               "channels-last (the detector's fast mode, `Precision.BF16`). Measured when the report runs, for "
               "each variant's seed-0 checkpoint (its seeds share the architecture): the machine's load at that "
               "time counts."),
              ""]
    stages = sorted({k for e in variants.values() for k in e["latency_ms"] if k != "total"})
    rows = [[name, _f(e["latency_ms"].get("total"), 1), _f(e.get("latency_ms_bf16", {}).get("total"), 1),
             *(_f(e["latency_ms"].get(s), 1) for s in stages), _f(e.get("latency_load"), 2)]
            for name, e in variants.items()]
    lines += [_table(["variant", "fp32", "bf16", *stages, "load (1 min)"], rows), "",
              "## Reproduction: recomputed vs committed validation metrics", "",
              ("The largest absolute difference over mAP, NDS, every per-class AP and TP error between this "
               "report's radar-on numbers and the checkpoint's `val_metrics.json` (written at the end of training; "
               "fractions, as there), for every seed's checkpoint; `python main.py eval --checkpoint "
               "assets/zoo/<variant>[/seed<k>]` prints the same comparison."),
              ""]
    rows, other = [], {}
    for name, e in variants.items():
        seeds = e.get("seeds") or {"0": e}
        for k in sorted(seeds, key=int):
            s = seeds[k]
            rows.append([name, k, s.get("evaluated", "-"), str(s.get("threads", "-")), _f(_dig(s, MAP), 6),
                         _f(_dig(s, NDS), 6),
                         "not compared (other data)" if s.get("committed_other_data") else
                         "not compared (damaged val_metrics.json)" if s.get("committed_unreadable") else
                         "-" if s.get("difference_to_committed") is None else f"{s['difference_to_committed']:.3g}"])
            if s.get("committed_other_data"):
                other[name if k == "0" else f"{name} seed {k}"] = s["committed_other_data"]
    lines += [_table(["variant", "seed", "evaluated", "threads", "mAP", "NDS", "largest difference"], rows), ""]
    if other:
        lines += ["Not compared: the committed metrics were computed on other data than this report's "
                  "(" + "; ".join(f"{n}: {why}" for n, why in other.items()) + ").", ""]
    for g in groups:
        lines += _paper_comparison(g.trained, g.head)
    lines += _seeds_section(groups, chart)
    if results.get("pilot"):
        lines += render_pilot(results["pilot"])
    if convergence is not None:
        lines += ["## Convergence study", "",
                  f"![Convergence study of lo and full_cs]({convergence})", "",
                  "The convergence study of `lo` and `full_cs`: their validation curves over a longer training.", ""]
    return "\n".join(lines)


READOUT_TITLE = "Radar Doppler velocity read-out (post-process, not in the paper)"
# (column, path into the model's radar-on metrics / the read-out's metrics, digits, scale)
_READOUT_COLUMNS = (("NDS", ("nd_score",), 2, 100.0), ("mAP", ("mean_ap",), 2, 100.0),
                    ("mAVE", ("tp_errors", "vel_err"), 3, 1.0), ("car AVE", ("label_tp_errors", "car", "vel_err"), 3, 1.0),
                    ("mAOE", ("tp_errors", "orient_err"), 3, 1.0),
                    ("car AOE", ("label_tp_errors", "car", "orient_err"), 3, 1.0))
_READOUT_DELTAS = ("NDS", "mAVE", "car AOE")


def _delta(s: Spread | None, scale: float, digits: int) -> str:
    """A paired difference's cell: "+3.45 ± 0.20" (mean ± std of the per-seed differences), "-" without one."""
    if s is None:
        return "-"
    return f"{scale * s.mean:+.{digits}f}" + ("" if s.std is None else f" ± {scale * s.std:.{digits}f}")


def _readout_share(e: dict, key: str) -> str:
    """The share of boxes the read-out decided (key "decided") or turned ("flipped"), in %, over the seeds."""
    return format_spread(Spread.of(s[READOUT][key] / s[READOUT]["boxes"] for s in seed_entries(e)
                                   if READOUT in s and s[READOUT]["boxes"]), 100.0, 1, count=False)


def readout_section(variants: dict) -> list[str]:
    """Each CenterHead variant's model alone, then with the radar Doppler read-out applied to the same
    predictions (`lirafusion/model/radar_velocity.py`); mean ± std over the seeds that have it."""
    names = [n for n, e in variants.items() if any(READOUT in s for s in seed_entries(e))]
    if not names:
        return []
    rows = []
    for name in names:
        e = variants[name]
        with_r = {**e, "seeds": {k: s for k, s in (e.get("seeds") or {"0": e}).items() if READOUT in s}}
        model = [_cell(with_r, (*ON, *path), digits, scale) for _, path, digits, scale in _READOUT_COLUMNS]
        read = [_cell(with_r, (READOUT, "overall", *path), digits, scale) for _, path, digits, scale in _READOUT_COLUMNS]
        gain = [_delta(_paired(with_r, (READOUT, "overall", *path), (*ON, *path)), scale, digits)
                for c, path, digits, scale in _READOUT_COLUMNS if c in _READOUT_DELTAS]
        lidar_only = e.get("sensor") == "LO"
        rows.append([name, e.get("sensor", "-"), *model, "-", "-", "-", "-", "-", _n_seeds(with_r)])
        rows.append([f"{name} + radar read-out", "LR", *read, *gain, _readout_share(with_r, "decided"),
                     _readout_share(with_r, "flipped"), _n_seeds(with_r)])
        if lidar_only:  # the read-out reads the radar: a LiDAR-only model with it is a LiDAR + radar system
            rows[-1][0] += " (LiDAR + radar)"
    head = ["variant", "Sensor", *(c for c, *_ in _READOUT_COLUMNS), *(f"Δ {c}" for c in _READOUT_DELTAS), "boxes decided (%)",
            "headings turned (%)", SEEDS_COLUMN]
    return [f"## {READOUT_TITLE}", "",
            ("Each CenterHead model alone (its radar-on numbers, as in the tables above), then the same predictions "
             "with each box's velocity read from the radar's ego-compensated Doppler: the median radial speed of the "
             "radars' two newest sweeps' returns inside the box (+ 1 m) divided by the cosine between heading and "
             "line of sight, the heading turned by π where that says the object moves backwards faster than 1 m/s; "
             "boxes without a return or seen side-on keep the model's velocity (`lirafusion/model/radar_velocity.py`, "
             "docs/design.md §4). A hand-written post-process, not in the paper and not the model's output: off by "
             "default (`main.py eval --checkpoint ... --radar-velocity doppler` prints the same), in no other table. "
             "It reads the radar, so a LiDAR-only model with it is a LiDAR + radar system. Δ is the read-out minus "
             "the model, paired within each seed; mAP cannot change (positions, sizes and scores are kept)."),
            "", _table(head, rows), ""]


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
        rows.append([_label(name), e["sensor"], _cell(e, NDS), _cell(e, MAP),
                     *(_cell(e, (*ON, "mean_dist_aps", c), 1) for c, _ in columns), _n_seeds(e)])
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
            _table(["Method", "Sensor", "NDS", "mAP", *(abbr for _, abbr in columns), SEEDS_COLUMN], rows), ""]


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
        runtime = f"{fps(e['latency_ms'].get('total'))} / {fps(e.get('latency_ms_bf16', {}).get('total'))}"
        rows.append([_label(name), e["sensor"], runtime, *(_cell(e, (*ON, "tp_errors", k), 3, 1.0) for k, _ in TP_COLUMNS),
                     _n_seeds(e)])
    rows += [[f"*paper* {r.method}", r.sensor, f"{r.values['FPS']:.1f} (RTX A6000)", *(_published(r, c, 3) for c in tp), ""]
             for r in TABLE_IV.rows]
    return [f"## Table IV: runtime and TP errors ({g.head})", "",
            (f"Runtime here: frames per second, fp32 / bf16, batch 1 on this machine's CPU ({latency_threads} threads; "
             f"seed 0; the latency section below). {_published_note(TABLE_IV)}"), "",
            _table(["Method", "Sensor", "Runtime (FPS)", *tp, SEEDS_COLUMN], rows), ""]


def _comparable(base: dict | None, e: dict) -> bool:
    # A gain only over the same classes: a 7-class mean against a 10-class one says nothing of the radar.
    return base is not None and base.get("classes") == e.get("classes")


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
        with_gain = name != g.lo and _comparable(base, e)
        row = [_label(name), e["sensor"]]
        for group, metric in cells:
            path = ("radar_on", breakdown, group, metric)
            s = over_seeds(e, path)
            text = format_spread(s, count=False)
            if with_gain and s is not None:
                b = over_seeds(base, path)
                text += "" if b is None else f" ({format_gain(s, b)})"
            row.append(text)
        rows.append([*row, _n_seeds(e)])
    return rows


def _paper_gain_rows(table: PaperTable, columns: list[str]) -> list[list]:
    """The paper's rows of a breakdown table, each with its gain over the table's first (LiDAR-only) row."""
    lo_row = table.rows[0]
    return [[f"*paper* {r.method}", r.sensor, *(_published(r, c, 2, None if r is lo_row else lo_row) for c in columns), ""]
            for r in table.rows]


def _gain_note(g: _Group) -> str:
    base = g.trained.get(g.lo)
    n = "" if base is None else f", {_seeds_phrase(base)}"
    return (f"In parentheses: the gain over LiDAR-only (`{g.lo}`{n}; the paper's FUTR3D-LO) in points, ± the "
            "combined spread.")


def _table_v(g: _Group) -> list[str]:
    bands = [band_name(a, b) for a, b in DISTANCE_BANDS]
    rows = _gain_rows(g, "by_distance", [(b, "mean_ap") for b in bands])
    columns = [f"[{a:g},{b:g}] m" for a, b in DISTANCE_BANDS]  # the paper's band names
    rows += _paper_gain_rows(TABLE_V, columns)
    return [f"## Table V: mAP by object distance from the ego ({g.head})", "",
            (f"{_gain_note(g)} A class with no GT in a band is left out of that band's mean. "
             f"{_published_note(TABLE_V)}"), "",
            _table(["Method", "Sensor", *columns, SEEDS_COLUMN], rows), ""]


def _table_vi(g: _Group) -> list[str]:
    keys = [(metric, key, paper, weather) for metric, key in (("NDS", "nd_score"), ("mAP", "mean_ap"))
            for paper, weather in WEATHER_COLUMNS]
    rows = _gain_rows(g, "by_weather", [(weather, key) for _, key, _, weather in keys])
    columns = [f"{metric} {paper}" for metric, _, paper, _ in keys]
    rows += _paper_gain_rows(TABLE_VI, columns)
    return [f"## Table VI: by weather ({g.head})", "",
            ("Sunny: frames whose scene description does not mention rain; rainy: those that do. "
             f"{_gain_note(g)} {_published_note(TABLE_VI)}"), "",
            _table(["Method", "Sensor", *columns, SEEDS_COLUMN], rows), ""]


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
        rows.append([_label(name), e["sensor"], _cell(e, NDS), _cell(e, MAP), _cell(e, (*ON, "tp_errors", "vel_err"), 3, 1.0),
                     _cell(e, (*ON, "mean_dist_aps", "car"), 1), _n_seeds(e)])
    rows += _paper_rows(TABLE_VII, ["NDS", "mAP", "mAVE", "car"], [2, 2, 3, 1])
    lo, early, middle, full = (g.zoo_name(f, gate) for f, gate in ABLATION_ROWS)
    return [f"## Table VII: ablation of the fusion modules ({g.head})", "",
            (f"`{lo}`: LiDAR only; `{early}`: joint voxel encoder; `{middle}`: gated BEV fusion; `{full}`: both "
             f"(LiRaFusion). AP car in the last column. {_published_note(TABLE_VII)}"), "",
            _table(["Method", "Sensor", "NDS", "mAP", "mAVE", "AP car", SEEDS_COLUMN], rows), ""]


def _table_viii(g: _Group) -> list[str]:
    present = _ablation_names(g, GATE_ROWS)
    if not present:
        return []
    rows = []
    for name in present:
        if name in g.untrained:
            rows.append(g.untrained_row(name, 2))
            continue
        e = g.trained[name]
        rows.append([_label(name), e["sensor"], _cell(e, NDS), _cell(e, MAP), _n_seeds(e)])
    rows += _paper_rows(TABLE_VIII, ["NDS", "mAP"], [2, 2])
    full_cc, full_cs = (g.zoo_name(f, gate) for f, gate in GATE_ROWS[2:])
    return [f"## Table VIII: gated network design ({g.head})", "",
            ("`_cc`: channel-constant gates (one per BEV cell), `_cs`: channel-specific (one per channel and cell). "
             f"The paper compares them with middle fusion only; `{full_cc}` / `{full_cs}` are the same pair with early "
             f"fusion on (ours only). {_published_note(TABLE_VIII)}"), "",
            _table(["Method", "Sensor", "NDS", "mAP", SEEDS_COLUMN], rows), ""]


def _paper_comparison(variants: dict, head: str) -> list[str]:
    """Gains over the head's LiDAR-only model here next to the published gain of the same head (points of
    NDS / mAP, ± the combined spread over seeds); `variants` are that head's."""
    lo_name = variant_for(FusionMode.LO, CS, _HEAD_KINDS[head]).name
    if lo_name not in variants:
        return []
    table = MAIN_TABLE_BY_HEAD[head]
    lo, full = table.row(BASELINE_OF[table.number]), table.row("LiRaFusion")
    base = variants[lo_name]
    gain = (full.values["NDS"] - lo.values["NDS"], full.values["mAP"] - lo.values["mAP"])
    lines = [f"## Gain over LiDAR-only, here and in the published numbers of the same head ({head})", "",
             (f"Published ({PAPER}, Table {table.number}: {table.caption}): {full.method} {full.values['NDS']:.2f} NDS / "
              f"{full.values['mAP']:.2f} mAP vs {lo.method} {lo.values['NDS']:.2f} / {lo.values['mAP']:.2f}: "
              f"{gain[0]:+.2f} NDS, {gain[1]:+.2f} mAP points. Here, in points, over `{lo_name}` "
              f"({_seeds_phrase(base)}; ± the combined spread):"), ""]
    rows, skipped = [], []
    for name, e in variants.items():
        if name == lo_name:
            continue
        if not _comparable(base, e):  # another class set: its mean is not the radar's gain
            skipped.append(name)
            continue
        rows.append([_label(name), format_gain(over_seeds(e, NDS), over_seeds(base, NDS)),
                     format_gain(over_seeds(e, MAP), over_seeds(base, MAP)), _n_seeds(e)])
    lines += [_table(["variant", "NDS gain", "mAP gain", SEEDS_COLUMN], rows), ""]
    if skipped:
        lines += [f"Not compared: {', '.join(f'`{n}`' for n in skipped)} (scored over other classes than `{lo_name}`).", ""]
    return lines


# ----- what the seeds say: the paper's orderings checked against the spread over seeds -----

LO, EARLY, MIDDLE, FULL = FusionMode.LO, FusionMode.EARLY, FusionMode.MIDDLE, FusionMode.FULL
LIRAFUSION = "LiRaFusion"
# The claim that LiRaFusion beats LiDAR-only by a margin, in NDS fractions (2 points).
LIRAFUSION_MARGIN = 0.02


@dataclass(frozen=True)
class Ordering:
    """One of the paper's orderings: variant a (fusion, gate) > variant b, with the published rows it reads it
    from (`table` None: the head's main table, Table I or II, against its LiDAR-only row)."""

    title: str
    a: tuple[FusionMode, GateMode]
    b: tuple[FusionMode, GateMode]
    table: PaperTable | None
    paper_a: str
    paper_b: str | None  # None: the main table's LiDAR-only baseline (BASELINE_OF)
    nds_margin: float = 0.0


_CS_ROW, _CC_ROW = "LiRaFusion-middle (channel-specific)", "LiRaFusion-middle (channel-constant)"  # Table VIII
ORDERINGS: tuple[Ordering, ...] = (
    Ordering("full > middle", (FULL, CS), (MIDDLE, CS), TABLE_VII, LIRAFUSION, "LiRaFusion-middle"),
    Ordering("full > early", (FULL, CS), (EARLY, CS), TABLE_VII, LIRAFUSION, "LiRaFusion-early"),
    Ordering("middle > lo", (MIDDLE, CS), (LO, CS), TABLE_VII, "LiRaFusion-middle", "FUTR3D-LO"),
    Ordering("early > lo", (EARLY, CS), (LO, CS), TABLE_VII, "LiRaFusion-early", "FUTR3D-LO"),
    Ordering("channel-specific > channel-constant (middle fusion)", (MIDDLE, CS), (MIDDLE, CC), TABLE_VIII,
             _CS_ROW, _CC_ROW),
    Ordering("channel-specific > channel-constant (full fusion; the paper's pair is middle fusion's, this one ours only)",
             (FULL, CS), (FULL, CC), TABLE_VIII, _CS_ROW, _CC_ROW),
    Ordering("LiRaFusion > LiDAR-only by ≥ 2 NDS points", (FULL, CS), (LO, CS), None, LIRAFUSION, None,
             nds_margin=LIRAFUSION_MARGIN),
)


def _published_diff(table: PaperTable, a: str, b: str, column: str) -> float | None:
    va, vb = table.row(a).values.get(column), table.row(b).values.get(column)
    return None if va is None or vb is None else va - vb


def _check(g: _Group, a: str, b: str, sa: Spread | None, sb: Spread | None, unit: str, margin: float = 0.0,
           a_label: str | None = None, b_label: str | None = None) -> Claim:
    """`claim` for two of this head's variants, saying why a side has no values (not trained, no such subset,
    other classes)."""
    ea, eb = g.trained.get(a), g.trained.get(b)
    la, lb = a_label or a, b_label or b
    if ea is None or eb is None:
        return claim(la, lb, None if ea is None else sa, None if eb is None else sb, unit, margin=margin)
    if not _comparable(ea, eb):
        return Claim(Verdict.MISSING, f"{la} > {lb}: not compared (scored over other classes)")
    return claim(la, lb, sa, sb, unit, margin=margin, missing="no value on this data")


def _ordering_lines(g: _Group, o: Ordering) -> list[str]:
    a, b = g.zoo_name(*o.a), g.zoo_name(*o.b)
    table = o.table or g.main
    paper_b = o.paper_b or BASELINE_OF[table.number]
    lines = []
    for metric, path in (("NDS", NDS), ("mAP", MAP)):
        pub = _published_diff(table, o.paper_a, paper_b, metric)
        margin = o.nds_margin if metric == "NDS" else 0.0
        if metric == "mAP" and (pub is None or pub <= 0):
            continue  # the paper's own mAP does not order this pair: no mAP claim to check
        ea, eb = g.trained.get(a), g.trained.get(b)
        c = _check(g, a, b, None if ea is None else over_seeds(ea, path), None if eb is None else over_seeds(eb, path),
                   f"{metric} points", margin)
        paper = "" if pub is None else f"; paper, Table {table.number}: {pub:+.2f}"
        unmargined = " (no margin on mAP)" if o.nds_margin and metric == "mAP" else ""
        lines.append(f"- {o.title}, {metric}: {c.sentence}{unmargined}{paper}")
    return lines


def _interaction_lines(g: _Group) -> list[str]:
    """The claims "radar helps more in rain" and "the gain grows with range": LiRaFusion's gain over LiDAR-only in one
    subset vs another. Per seed each model's subset difference (rain − clear, far − near) is paired within
    its checkpoint; the claim compares those of full_cs and lo, which is the gain's difference."""
    full, lo = g.zoo_name(FULL, CS), g.zoo_name(LO, CS)
    rain, clear = Weather.RAIN.value, Weather.CLEAR.value
    near, far = band_name(*DISTANCE_BANDS[0]), band_name(*DISTANCE_BANDS[-1])
    lines = []

    def one(title: str, metric: str, key: str, breakdown: str, hi: str, lo_group: str, pub: float, what: str) -> None:
        ef, el = g.trained.get(full), g.trained.get(lo)
        hi_path, lo_path = ("radar_on", breakdown, hi, key), ("radar_on", breakdown, lo_group, key)
        sf = None if ef is None else _paired(ef, hi_path, lo_path)
        sl = None if el is None else _paired(el, hi_path, lo_path)
        c = _check(g, full, lo, sf, sl, f"{metric} points", a_label=f"{full} ({what})", b_label=f"{lo} ({what})")
        gains = ""
        if ef is not None and el is not None and _comparable(ef, el):
            gh = format_gain(over_seeds(ef, hi_path), over_seeds(el, hi_path))
            gl = format_gain(over_seeds(ef, lo_path), over_seeds(el, lo_path))
            gains = f" (gain over `{lo}`: {gh} in {hi}, {gl} in {lo_group})"
        lines.append(f"- {title}, {metric}: {c.sentence}{gains}; paper: {pub:+.2f}")

    for metric, key in (("NDS", "nd_score"), ("mAP", "mean_ap")):
        pub = (_published_diff(TABLE_VI, LIRAFUSION, "FUTR3D-LO", f"{metric} rainy")
               - _published_diff(TABLE_VI, LIRAFUSION, "FUTR3D-LO", f"{metric} sunny"))
        one("radar helps more in rain", metric, key, "by_weather", rain, clear, pub, "rain − clear")
    columns = [f"[{a:g},{b:g}] m" for a, b in DISTANCE_BANDS]  # Table V's band names
    pub = (_published_diff(TABLE_V, LIRAFUSION, "FUTR3D-LO", columns[-1])
           - _published_diff(TABLE_V, LIRAFUSION, "FUTR3D-LO", columns[0]))
    one("the gain grows with range", "mAP", "mean_ap", "by_distance", far, near, pub, "far − near")
    return lines


def _seeds_section(groups: list[_Group], chart: str | None) -> list[str]:
    lines = ["## What the seeds say", "", COMBINED_SPREAD_RULE, "",
             ("The orderings are the paper's ablations (Tables VII, VIII: TransHead rows) and its main table's gain "
              "(Table I or II, the head's own), each checked per head on NDS and, where the paper's own mAP orders "
              "the pair the same way, on mAP; \"paper\" is its published difference in points. \"Radar helps more "
              "in rain\" and \"the gain grows with range\" compare LiRaFusion's (full fusion, channel-specific) gain "
              "over LiDAR-only between subsets, radar on (the fusion-minus-LiDAR-only gain of Tables V and VI, not "
              "radar on vs off: a model trained with radar always is off its training data without it): per seed, "
              f"each model's rain − clear (far − near: {band_name(*DISTANCE_BANDS[-1])} − "
              f"{band_name(*DISTANCE_BANDS[0])}) metric of the same checkpoint, then the two models' compared, "
              "which is the gain's difference."), ""]
    if chart is not None:
        lines += [f"![NDS per variant over seeds]({chart})", "",
                  ("NDS per variant: one dot per seed, the mean with ± one sample std; the paper's published NDS of "
                   "the same row (real nuScenes) on its own axis, at the same points per unit height, so gaps "
                   "compare and levels do not."), ""]
    for g in groups:
        lines += [f"### {g.head}", ""]
        if not g.trained:  # every line would say "not trained"
            lines += [f"No {g.head} model is trained yet: nothing to check.", ""]
            continue
        for o in ORDERINGS:
            lines += _ordering_lines(g, o)
        lines += _interaction_lines(g)
        lines.append("")
    return lines


# ----- the chart: NDS per variant over seeds, beside the paper's -----

def _paper_nds(g: _Group, name: str) -> tuple[float, str] | None:
    """The published NDS of the row a variant reproduces and its table, in the head's own tables (the TransHead's
    ablations too); None for a variant the paper has no row of."""
    v = _ZOO.get(name)
    if v is None or v.train_args:
        return None
    method = paper_method(v)
    if method is None:
        method = {(FULL, CS): LIRAFUSION, (MIDDLE, CS): "LiRaFusion-middle", (EARLY, CS): "LiRaFusion-early",
                  (MIDDLE, CC): _CC_ROW}.get((v.fusion, v.gate if v.fusion.middle_fusion else CS))
    tables = [g.main, *((TABLE_VII, TABLE_VIII) if _HEAD_KINDS[g.head] is HeadKind.TRANS else ())]
    for t in tables:
        try:
            return t.row(method).values["NDS"], t.number
        except KeyError:
            continue
    return None


def _span(values: list[float]) -> tuple[float, float]:
    return (min(values), max(values)) if values else (0.0, 0.0)


def write_nds_chart(results: dict, path: Path) -> Path:
    """NDS per trained variant, one panel per head: a dot per seed, the mean with ± one sample std, and the
    paper's published NDS of the same row (real nuScenes) on a right-hand axis scaled to the same points per
    unit height (the levels differ by tens of points; the gaps are what compare)."""
    groups = [g for g in _groups(results) if g.trained]
    if not groups:
        raise ValueError("no evaluated variant to draw")
    widest = max(len(g.trained) for g in groups)
    fig = Figure(figsize=(max(6.5, 0.9 * widest + 2.0) * len(groups), 5.0), dpi=110, layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, len(groups), squeeze=False)[0]
    any_paper = False
    for ax, g in zip(axes, groups):
        names = [n for n in g.names if n in g.trained]
        ours, paper = [], []
        for i, name in enumerate(names):
            s = over_seeds(g.trained[name], NDS)
            if s is None:
                continue
            vals = [100 * v for v in s.values]
            jitter = [(k - (s.n - 1) / 2) * 0.05 for k in range(s.n)]
            ax.scatter([i - 0.12 + j for j in jitter], vals, s=16, color="tab:blue", alpha=0.6, zorder=3)
            std = 0.0 if s.std is None else 100 * s.std
            ax.errorbar([i - 0.12], [100 * s.mean], yerr=[std], fmt="_", markersize=14, color="black", capsize=5, zorder=4)
            ours += [100 * s.mean - std, 100 * s.mean + std, *vals]
            pub = _paper_nds(g, name)
            if pub is not None:
                paper.append((i + 0.18, pub[0]))
        n_seeds = [len(seed_entries(g.trained[n])) for n in names]
        ax.set_xticks(range(len(names)), [f"{n}\n({k} seed{'' if k == 1 else 's'})" for n, k in zip(names, n_seeds)],
                      rotation=35, ha="right", fontsize=8)
        ax.set_xlim(-0.6, len(names) - 0.4)
        ax.set_ylabel("NDS here (%, simulator val)", color="tab:blue")
        ax.set_title(g.head)
        ax.grid(axis="y", alpha=0.3)
        lo, hi = _span(ours)
        plo, phi = _span([v for _, v in paper])
        height = max(hi - lo, phi - plo, 1.0) * 1.25  # one span for both axes: a point is as tall on either
        ax.set_ylim((lo + hi) / 2 - height / 2, (lo + hi) / 2 + height / 2)
        if paper:
            pax = ax.twinx()
            pax.scatter([x for x, _ in paper], [v for _, v in paper], marker="D", s=36, facecolors="white",
                        edgecolors="tab:red", zorder=3)
            pax.set_ylim((plo + phi) / 2 - height / 2, (plo + phi) / 2 + height / 2)
            pax.set_ylabel("NDS, paper (real nuScenes val, %)", color="tab:red")
            any_paper = True
    handles = [Line2D([], [], color="tab:blue", marker="o", linestyle="", alpha=0.6, label="one seed"),
               Line2D([], [], color="black", marker="_", markersize=12, label="mean ± std over seeds")]
    if any_paper:
        handles.append(Line2D([], [], color="tab:red", marker="D", markerfacecolor="white", linestyle="",
                              label="paper (real nuScenes), right axis"))
    fig.legend(handles=handles, loc="outside lower center", ncols=len(handles), fontsize=8)  # below: clear of the data
    fig.suptitle("NDS per variant over training seeds (both axes: the same points per unit height)", fontsize=9)
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    return atomic_write_bytes(path, buf.getvalue())


# ----- the pilot (issue 23's open choices) and the from-scratch check, from their committed records -----
# The queue lands each pilot run in assets/pilot/<name>/ (lirafusion/zoo/queue.py, `Queue._land_pilot`): pilot.json
# (its line), val_metrics.json (the last validation), the validation history, train_config.json and the training
# log. Each is read beside the committed run it is read against: a zoo folder's val_metrics.json (docs/design.md
# §1 "Budgeted protocol"). Nothing here is evaluated anew: these are the numbers training's validation wrote.

# A pilot's validation history: the queue copies the run folder's metrics.json; a zoo folder names it val_history.json.
PILOT_HISTORY_FILES = (VAL_HISTORY_FILE, HISTORY_FILE)


@dataclass(frozen=True)
class PilotColumn:
    """A value of a pilot table: its key in the record's `values`, the metrics path it is read from (None: the
    training log's core-minutes), and how it is shown (scale 100: in points, as the paper's tables)."""

    key: str
    label: str
    path: tuple[str, ...] | None
    scale: float = 1.0
    digits: int = 3

    def cell(self, x) -> str:
        return "-" if _missing(x) else f"{self.scale * x:.{self.digits}f}"

    def delta(self, d) -> str:
        return "" if _missing(d) else f" ({self.scale * d:+.{self.digits}f})"


NDS_COLUMN = PilotColumn("nds", "NDS", ("nd_score",), 100.0, 2)
PILOT_COLUMNS: tuple[PilotColumn, ...] = (
    NDS_COLUMN, PilotColumn("map", "mAP", ("mean_ap",), 100.0, 2),
    PilotColumn("maoe", "mAOE", ("tp_errors", "orient_err")), PilotColumn("mave", "mAVE", ("tp_errors", "vel_err")))
CORE_MINUTES = PilotColumn("core_min", "train core-min", None, 1.0, 1)  # the epochs' training, validations not counted
CAR_MAVE = PilotColumn("car_mave", "car mAVE", ("label_tp_errors", "car", "vel_err"))
CAR_AOE = PilotColumn("car_aoe", "car AOE", ("label_tp_errors", "car", "orient_err"))
RARE_CLASSES = ("bicycle", "motorcycle", "bus", "construction_vehicle")  # the ones CBGS is meant to lift
RARE_AP = tuple(PilotColumn(f"ap_{c}", f"AP {c}", ("mean_dist_aps", c), 100.0, 1) for c in RARE_CLASSES)


@dataclass(frozen=True)
class PilotQuestion:
    """One of issue 23's open choices: the pilot runs that settle it, the protocol run they are read against
    (`reference`, a `ProtocolRun.name` of seed 0; None: the first pilot is the others' base), and its own columns."""

    key: str
    title: str
    text: str
    pilots: tuple[str, ...]  # PILOT_RUNS names
    reference: str | None
    columns: tuple[PilotColumn, ...]
    spread_of: str  # the protocol run whose committed seeds give the seed noise
    curve: bool = False  # also the pilots' NDS by epoch with its core-seconds, and NDS at equal core-minutes

    def all_columns(self) -> tuple[PilotColumn, ...]:
        return (*PILOT_COLUMNS, *self.columns)

    def noise_columns(self) -> tuple[PilotColumn, ...]:
        """The columns whose Δ is measured against the seed noise: NDS and the question's own metrics."""
        return (NDS_COLUMN, *(c for c in self.columns if c.path is not None))


PILOT_QUESTIONS: tuple[PilotQuestion, ...] = (
    PilotQuestion("shape", "the lite shape", (
        "The first zoo's lite shape (`wide`) against `lean64`, each a lo pretrain of seed 0 for about the same "
        "core-minutes (more epochs for the cheaper step). Δ: lean64 − wide."),
        ("shape_wide", "shape_lean64"), None, (CORE_MINUTES,), schedule.PRETRAIN_NAME, curve=True),
    PilotQuestion("k", "K, the fine-tune's epochs", (
        f"full_cs fine-tuned from seed 0's lo pretrain for K epochs, beside the zoo's full_cs seed 0 (K = "
        f"{schedule.FINETUNE_EPOCHS}, `FINETUNE_EPOCHS`, chosen by these runs). Δ: pilot − zoo."),
        ("k2_full_cs", "k3_full_cs", "k4_full_cs"), "full_cs", (), "full_cs"),
    PilotQuestion("velocity", "the velocity code weight", (
        "full_cs fine-tuned with the box code's velocity weight 1.0, beside the zoo's full_cs seed 0 (the paper's "
        f"{CODE_WEIGHTS[8]:g}). Δ: pilot − zoo."),
        ("vel1_full_cs",), "full_cs", (CAR_MAVE,), "full_cs"),
    PilotQuestion("cbgs", "class-balanced sampling (CBGS)", (
        "full_cs fine-tuned on CBGS's resampled frame list, cut to a plain epoch's frames, beside the zoo's "
        "full_cs seed 0 (no CBGS). AP of the rare classes. Δ: pilot − zoo."),
        ("cbgs_full_cs",), "full_cs", RARE_AP, "full_cs"),
    PilotQuestion("k_trans", "K for the TransHead", (
        "trans_lo fine-tuned 8 epochs from seed 0's lo pretrain, beside the zoo's trans_lo seed 0 (K = "
        f"{schedule.FINETUNE_EPOCHS}): the TransHead's head starts new rather than from lo's, so the CenterHead's "
        "K need not fit it. Δ: pilot − zoo."),
        ("k8_trans_lo",), "trans_lo", (), "trans_lo", curve=True),
    PilotQuestion("direction", "a direction classifier", (
        "lo fine-tuned from seed 0's lo pretrain with a 2-bin direction classifier added to the CenterHead (SECOND's; "
        "not in the paper), beside the zoo's lo seed 0: whether it takes out the sin/cos regression's front/back "
        "flips. Δ: pilot − zoo."),
        ("dir_lo",), "lo", (CAR_AOE, CORE_MINUTES), "lo"),
    PilotQuestion("input_scale", "the voxel features' scale", (
        "lo fine-tuned from seed 0's lo pretrain with each voxel's x y z intensity dt brought to order 1 (x, y / 10 m, "
        "intensity / 10, dt in sweeps; the stem's copied weights divided to match, so it starts as lo), beside the "
        "zoo's lo seed 0 (raw features, as the paper's): whether a visible dt lets the LiDAR model learn motion. "
        "Δ: pilot − zoo."),
        ("o1_lo",), "lo", (CAR_MAVE, CAR_AOE), "lo"),
)
SCRATCH_PILOT = "scratch_full_cs"
SCRATCH_COLUMNS = PILOT_COLUMNS[:2]  # NDS, mAP
ONE_SEED_NOISE = "one seed: not separable from seed noise (no spread yet)"


def _number(x, path: Path, where: str):
    """A metric read from a record: a number or None (undefined); anything else is a damaged record."""
    if x is None or (isinstance(x, (int, float)) and not isinstance(x, bool)):
        return x
    raise DataFileError(path, f"{where} is not a number (got {type(x).__name__}); the record is damaged")


def _values(val: ValidationResult, path: Path, columns: tuple[PilotColumn, ...]) -> dict:
    out = {}
    for c in columns:
        if c.path is not None:
            out[c.key] = _number(_dig(val.metrics, c.path), path, "metrics." + ".".join(c.path))
    return out


def _read_val(folder: Path) -> tuple[Path, ValidationResult]:
    path = folder / VAL_METRICS_FILE
    val = ValidationResult.read(path)  # DataFileError naming the file when damaged
    if not isinstance(val.metrics, dict):
        raise DataFileError(path, "not a validation result (its metrics are not an object)")
    return path, val


def _train_config(folder: Path) -> dict | None:
    """A record's train_config.json (None without one); damaged: DataFileError naming it."""
    path = folder / RUN_CONFIG
    if not path.exists():
        return None
    doc = read_json(path, "training config")
    if not isinstance(doc, dict) or not isinstance(doc.get("train", {}), dict):
        raise DataFileError(path, "not a training config (expected an object with a `train` object)")
    return doc


def _epochs(val: ValidationResult, config: dict | None):
    """The epoch the record's last validation was taken at; else the run's length from its config."""
    if isinstance(val.epoch, int) and not isinstance(val.epoch, bool):
        return val.epoch
    e = ((config or {}).get("train") or {}).get("epochs")
    return e if isinstance(e, int) and not isinstance(e, bool) else None


def _warm_started(config: dict | None) -> bool:
    """Whether a run's config says it started `--init-from` another run (train.py records the warm start)."""
    if config is None:
        return False
    return bool(config.get("init_from") or (config.get("train") or {}).get("init_from"))


def _protocol_runs() -> dict[str, ProtocolRun]:
    return {r.name: r for r in schedule.protocol_runs()}


def protocol_queue_line(run: ProtocolRun) -> str:
    """The run's line in assets/zoo_queue.txt (`schedule.protocol_queue_text` writes them so)."""
    return f"pretrain lo {run.seed}" if run.stage is Stage.PRETRAIN else f"{run.variant.name} {run.seed}"


def _committed_dir(run: ProtocolRun, zoo: Path) -> Path:
    return queue.Queue([], zoo_dir=Path(zoo)).committed_dir(run)


def _seed_folders(run: ProtocolRun, zoo: Path) -> dict[int, Path]:
    """seed -> the committed folder of every seed of `run`'s variant and stage that has a val_metrics.json."""
    root = _committed_dir(run, zoo)
    found = {0: root} if (root / VAL_METRICS_FILE).is_file() else {}
    if root.is_dir():
        for d in sorted(root.iterdir()):
            tail = d.name[len(SEED_PREFIX):]
            if d.name.startswith(SEED_PREFIX) and tail.isdigit() and int(tail) > 0 and (d / VAL_METRICS_FILE).is_file():
                found[int(tail)] = d
    return dict(sorted(found.items()))


def _is_protocol(run: ProtocolRun, config: dict | None) -> bool:
    """Whether a committed folder holds the protocol's run: a fine-tune started `--init-from` (not a model of the
    first zoo, trained from scratch); a pretrain's folder only ever holds the protocol's."""
    return run.stage is Stage.PRETRAIN or _warm_started(config)


def _reference_record(run: ProtocolRun, zoo: Path, columns: tuple[PilotColumn, ...]) -> dict:
    """The committed record of a protocol run of seed 0, as a pilot table's row: its values, or why it has none."""
    folder = _committed_dir(run, zoo)
    rec = {"name": run.name, "role": "reference", "folder": _shown(folder), "seed": run.seed,
           "queue_line": protocol_queue_line(run)}
    if not (folder / VAL_METRICS_FILE).is_file():
        return {**rec, "status": "missing"}
    path, val = _read_val(folder)
    config = _train_config(folder)
    if not _is_protocol(run, config):
        return {**rec, "status": "not_protocol"}
    return {**rec, "status": "landed", "epochs": _epochs(val, config), "values": _values(val, path, columns),
            "_metrics": val.metrics}


def _spread_record(run: ProtocolRun, zoo: Path, columns: tuple[PilotColumn, ...]) -> dict:
    """The seed noise of a protocol run's variant: each column's Spread over its committed protocol seeds, as
    `over_seeds` reads a report entry's seeds."""
    seeds = {}
    for seed, folder in _seed_folders(run, zoo).items():
        path, val = _read_val(folder)
        if _is_protocol(run, _train_config(folder)):
            seeds[str(seed)] = {"radar_on": {"overall": _values(val, path, columns)}}
    entry = {"seeds": seeds}
    std = {}
    for c in columns:
        s = over_seeds(entry, (*ON, c.key)) if seeds else None
        std[c.key] = None if s is None else s.std
    return {"of": run.name, "seeds": sorted(int(k) for k in seeds), "std": std}


def _shown(path: Path) -> str:
    """A record's folder as the report names it: relative to the repository when inside it."""
    try:
        return Path(path).resolve().relative_to(queue.REPO).as_posix()
    except ValueError:
        return str(path)


def _check_pilot_doc(doc, path: Path) -> dict:
    if not isinstance(doc, dict):
        raise DataFileError(path, "not a pilot record (expected an object)")
    for k, kind in (("name", str), ("variant", str), ("stage", str), ("seed", int), ("flags", list)):
        if not isinstance(doc.get(k), kind) or isinstance(doc.get(k), bool):
            raise DataFileError(path, f"not a pilot record: `{k}` is not a {kind.__name__}")
    if not all(isinstance(f, str) for f in doc["flags"]):
        raise DataFileError(path, "not a pilot record: `flags` is not a list of strings")
    return doc


def _line_record(line: schedule.PilotLine) -> dict:
    """What the queue writes into a pilot's pilot.json for `line` (`queue.Pilot.record`)."""
    pretrain = line.variant == schedule.PRETRAIN_NAME
    return {"name": line.name, "variant": "lo" if pretrain else line.variant,
            "stage": (Stage.PRETRAIN if pretrain else Stage.FINETUNE).value, "seed": line.seed,
            "flags": shlex.split(line.flags)}


def read_training_log(folder: Path, locks: Path | None, name: str) -> costs.MeasuredLog | None:
    """A pilot's committed training log (train.log, or train.log.gz when the queue gzipped it), measured by
    `costs.measure_log` with the pauses `locks` still records for it (None: none taken out); None without a log.
    A damaged log is a DataFileError naming it."""
    pauses = [] if locks is None else costs.read_pauses(costs.pauses_path(locks, queue.pilot_lock_name(name)))
    plain, packed = folder / RUN_LOG, folder / (RUN_LOG + ".gz")
    if plain.exists():
        return costs.measure_log(plain, pauses)
    if not packed.exists():
        return None
    data = read_input(packed, "gzipped training log", costs.LOG_CAP)
    # Bounded: a log decompresses to at most the cap a plain log may have.
    unzip = zlib.decompressobj(wbits=16 + zlib.MAX_WBITS)
    try:
        text = unzip.decompress(data, costs.LOG_CAP.max_bytes + 1)
    except zlib.error as e:
        raise DataFileError(packed, f"not a gzipped training log ({e})") from None
    if len(text) > costs.LOG_CAP.max_bytes or unzip.unconsumed_tail:
        raise DataFileError(packed, f"decompresses past the cap of {costs.LOG_CAP.max_bytes} bytes for "
                                    f"{costs.LOG_CAP.why}")
    if not unzip.eof:
        raise DataFileError(packed, "a truncated gzip stream")
    return costs.measure_text(packed, decode_text(packed, text, "gzipped training log"), pauses)


def _pilot_record(line: schedule.PilotLine, pilot_dir: Path, columns: tuple[PilotColumn, ...],
                  locks: Path | None, curve: bool = False) -> dict:
    """A pilot run's committed record as a table row: its values (and, with `curve`, its NDS and core-seconds by
    epoch), or, not landed yet, the queue line that trains it."""
    folder = Path(pilot_dir) / line.name
    rec = {"name": line.name, "role": "pilot", "folder": _shown(folder), "seed": line.seed, "queue_line": line.line()}
    record_path = folder / queue.PILOT_RECORD
    if not record_path.exists():  # written last when a pilot lands: without it, not landed (or landing now)
        return {**rec, "status": "missing"}
    doc = _check_pilot_doc(read_json(record_path, "pilot record"), record_path)
    path, val = _read_val(folder)
    config = _train_config(folder)
    rec.update(status="landed", flags=doc["flags"], epochs=_epochs(val, config), values=_values(val, path, columns),
               _metrics=val.metrics)
    if doc != _line_record(line):  # the queue retrains it with the line's flags; until then these are the old ones
        rec["stale"] = f"recorded with `{' '.join(doc['flags'])}`, the queue line now says `{line.flags}`"
    measured = read_training_log(folder, locks, line.name)
    if measured is not None and measured.epochs:
        rec["log"] = _shown(measured.path)
        rec["values"]["core_min"] = sum(e.train_s * e.threads for e in measured.epochs) / 60
        rec["pauses_taken_out"] = locks is not None and (costs.pauses_path(locks, queue.pilot_lock_name(line.name))
                                                         .exists())
    if curve:
        rec["curve"] = _curve(folder, measured)
    return rec


def _curve(folder: Path, measured: costs.MeasuredLog | None) -> list[dict]:
    """NDS by epoch from the record's validation history, with each epoch's core-seconds from its log."""
    history_path = next((folder / n for n in PILOT_HISTORY_FILES if (folder / n).exists()), None)
    if history_path is None:
        return []
    history = read_history(history_path)
    core_s = {}
    for e in measured.epochs if measured is not None else ():
        if e.steps:  # a trained epoch (a log line of a validation done on resume has none)
            core_s[e.epoch] = e.train_s * e.threads
    out = []
    for h in history:
        nds = _number(h.nd_score, history_path, f"NDS of epoch {h.epoch}")
        out.append({"epoch": h.epoch, "nds": nds, "core_s": core_s.get(h.epoch)})
    return out


def _equal_cost(pilots: list[dict]) -> list[dict]:
    """For each ordered pair of landed curves (a, b): b's last validated epoch whose running training core-seconds
    stay within a's total, with its NDS beside a's at its end: NDS at equal core-minutes, as the epochs fell."""
    def running(p: dict) -> list[tuple[int, float, float | None]] | None:
        out, total = [], 0.0
        for pt in sorted(p.get("curve") or [], key=lambda pt: pt["epoch"] or 0):
            if pt["core_s"] is None or pt["epoch"] is None:
                return None  # an epoch without its time: no running total
            total += pt["core_s"]
            out.append((pt["epoch"], total, pt["nds"]))
        return out or None

    curves = {p["name"]: running(p) for p in pilots if p.get("status") == "landed"}
    out = []
    for a, ca in curves.items():
        for b, cb in curves.items():
            if a == b or ca is None or cb is None:
                continue
            budget, a_nds = ca[-1][1], ca[-1][2]
            within = [pt for pt in cb if pt[1] <= budget]
            e, spent, nds = within[-1] if within else (None, None, None)
            out.append({"budget_of": a, "budget_core_min": budget / 60, "budget_nds": a_nds, "run": b, "epoch": e,
                        "core_min": None if spent is None else spent / 60, "nds": nds})
    return out


def _deltas(rec: dict, base: dict, columns: tuple[PilotColumn, ...]) -> None:
    """Set rec's `delta` (rec − base, per column both have) unless the two were scored on other data."""
    if rec.get("status") != "landed" or base.get("status") != "landed":
        return
    other = data_difference(rec["_metrics"], base["_metrics"])
    if other:
        rec["other_data"] = other
        return
    a, b = rec["values"], base["values"]
    rec["delta"] = {c.key: a[c.key] - b[c.key] for c in columns
                    if not (_missing(a.get(c.key)) or _missing(b.get(c.key)))}


def _exceeds(diff: float, yardstick: float) -> bool:
    """|diff| > yardstick, a float's last bits aside (a Δ shown equal to the std is not beyond it)."""
    return abs(diff) - yardstick > 1e-9


def _noise(rec: dict, spread: dict, columns: tuple[PilotColumn, ...]) -> None:
    """Per column, whether |Δ| exceeds the reference variant's seed std (None without two seeds of it)."""
    if "delta" not in rec:
        return
    rec["beyond_seed_std"] = {c.key: (None if spread["std"].get(c.key) is None or c.key not in rec["delta"]
                                      else _exceeds(rec["delta"][c.key], spread["std"][c.key])) for c in columns}


def pilot_results(zoo: Path, pilot_dir: Path, locks: Path | None = None) -> dict:
    """The pilot's tables and the from-scratch check as numbers (RESULTS.json's `pilot`), read from the committed
    records: a record not there yet is a row with the queue line that trains it; a damaged one raises
    DataFileError naming its file (before the report's long evaluation: `build_report` reads this first)."""
    lines = {p.name: p for p in schedule.PILOT_RUNS}
    runs = _protocol_runs()
    questions = []
    for q in PILOT_QUESTIONS:
        columns = q.all_columns()
        pilots = [_pilot_record(lines[n], pilot_dir, columns, locks, curve=q.curve) for n in q.pilots if n in lines]
        ref = None if q.reference is None else _reference_record(runs[q.reference], zoo, columns)
        base = ref if ref is not None else (pilots[0] if pilots else None)
        spread = _spread_record(runs[q.spread_of], zoo, q.noise_columns())
        for p in pilots:
            if p is not base and base is not None:
                _deltas(p, base, columns)
                _noise(p, spread, q.noise_columns())
        d = {"key": q.key, "reference": ref, "pilots": pilots, "spread": spread}
        if q.curve:
            d["equal_cost"] = _equal_cost(pilots)
        questions.append(d)
    scratch = None
    if SCRATCH_PILOT in lines:
        fine, lo = (_reference_record(runs[n], zoo, SCRATCH_COLUMNS) for n in ("full_cs", "lo"))
        scratch = {"scratch": _pilot_record(lines[SCRATCH_PILOT], pilot_dir, SCRATCH_COLUMNS, locks),
                   "finetuned": fine, "lo": lo,
                   "spread": {"full_cs": _spread_record(runs["full_cs"], zoo, SCRATCH_COLUMNS),
                              "lo": _spread_record(runs["lo"], zoo, SCRATCH_COLUMNS)}}
        for key in ("scratch", "finetuned"):
            _deltas(scratch[key], lo, SCRATCH_COLUMNS)
        scratch["ranking"] = _ranking(scratch)
    out = {"pilot_dir": _shown(pilot_dir), "questions": questions, "scratch": scratch}
    _drop_metrics(out)
    return out


def _ranking(s: dict) -> dict:
    """Per metric: whether scratch and fine-tuned full_cs fall on the same side of lo, and whether each gap exceeds
    the seed spread (fine-tuned: std_full_cs + std_lo; scratch, one seed: the same yardstick, full_cs's seeds
    standing in for its own). None where a side has no value or no spread yet."""
    out = {}
    for c in SCRATCH_COLUMNS:
        ft, sc = (s[k].get("delta", {}).get(c.key) for k in ("finetuned", "scratch"))
        a, b = s["spread"]["full_cs"]["std"].get(c.key), s["spread"]["lo"]["std"].get(c.key)
        yard = None if a is None or b is None else a + b
        same = None if ft is None or sc is None else (ft > 0) == (sc > 0)
        out[c.key] = {"same_side": same, "yardstick": yard,
                      "finetuned_beyond": None if yard is None or ft is None else _exceeds(ft, yard),
                      "scratch_beyond": None if yard is None or sc is None else _exceeds(sc, yard)}
    return out


def _drop_metrics(x) -> None:
    """The full metrics were for comparing data; RESULTS.json keeps the table's numbers only."""
    if isinstance(x, dict):
        x.pop("_metrics", None)
        for v in x.values():
            _drop_metrics(v)
    elif isinstance(x, list):
        for v in x:
            _drop_metrics(v)


# Rendering, from RESULTS.json's `pilot` alone.

def _record_cells(rec: dict, columns: tuple[PilotColumn, ...], label: str) -> list[str]:
    status = rec.get("status")
    if status == "missing":
        what = "not landed yet" if rec["role"] == "pilot" else "not trained yet"
        return [label, f"{what}: `{rec['queue_line']}` (assets/zoo_queue.txt) trains it", *([""] * len(columns))]
    if status == "not_protocol":
        return [label, (f"`{rec['folder']}` is not the protocol's run yet (its train_config.json records no "
                        f"--init-from): `{rec['queue_line']}` trains it"), *([""] * len(columns))]
    values, delta = rec.get("values", {}), rec.get("delta", {})
    return [label, str(rec.get("epochs") if rec.get("epochs") is not None else "-"),
            *(c.cell(values.get(c.key)) + c.delta(delta.get(c.key)) for c in columns)]


def _row_label(rec: dict) -> str:
    return f"`{rec['name']}` (pilot, 1 seed)" if rec["role"] == "pilot" else f"`{rec['name']}` (zoo, seed {rec['seed']})"


def _spread_phrase(spread: dict) -> str:
    n = len(spread["seeds"])
    seeds = ", ".join(map(str, spread["seeds"])) or "none"
    return f"`{spread['of']}`'s seed std over {n} committed seed{'s' if n != 1 else ''} ({seeds})"


def _noise_line(rec: dict, base: dict, spread: dict, columns: tuple[PilotColumn, ...]) -> str | None:
    """What one pilot's Δ says against the reference variant's seed noise."""
    name = f"`{rec['name']}`"
    if rec.get("status") != "landed":
        return None
    if base is None or base.get("status") != "landed":
        return f"- {name}: no Δ (`{base['name'] if base else '?'}` has no comparable record yet)."
    if rec.get("other_data"):
        return f"- {name}: not compared: scored on other data than `{base['name']}` ({rec['other_data']})."
    if len(spread["seeds"]) < 2:
        return f"- {name}: {ONE_SEED_NOISE}."
    parts = []
    for c in columns:
        d, std = rec.get("delta", {}).get(c.key), spread["std"].get(c.key)
        if d is None or std is None:
            parts.append(f"{c.label}: no value")
            continue
        beyond = _exceeds(d, std)
        parts.append(f"{c.label} |Δ| {c.scale * abs(d):.{c.digits}f} {'>' if beyond else '≤'} std "
                     f"{c.scale * std:.{c.digits}f}: {'beyond' if beyond else 'within'} the seed noise")
    return f"- {name} (one seed) against {_spread_phrase(spread)}: " + "; ".join(parts) + "."


def _stale_lines(recs: list[dict]) -> list[str]:
    return [f"- `{r['name']}` is stale: {r['stale']}; the queue trains it again." for r in recs if r.get("stale")]


def _pilot_question_lines(q: PilotQuestion, d: dict) -> list[str]:
    columns = q.all_columns()
    recs = ([d["reference"]] if d["reference"] else []) + d["pilots"]
    rows = [_record_cells(r, columns, _row_label(r)) for r in recs]
    base = d["reference"] if d["reference"] else (d["pilots"][0] if d["pilots"] else None)
    lines = [f"### {q.title[0].upper()}{q.title[1:]}", "", q.text, "",
             _table(["run", "epochs", *(c.label for c in columns)], rows), ""]
    notes = [n for r in d["pilots"] if r is not base and (n := _noise_line(r, base, d["spread"], q.noise_columns()))]
    notes += _stale_lines(d["pilots"])
    if notes:
        lines += [*notes, ""]
    if q.curve:
        lines += _curve_lines(d["pilots"])
        lines += _equal_cost_lines(d.get("equal_cost") or [])
    return lines


def _equal_cost_lines(pairs: list[dict]) -> list[str]:
    out = []
    for x in pairs:
        head = f"- Within `{x['budget_of']}`'s {x['budget_core_min']:.1f} train core-min, `{x['run']}` "
        if x["epoch"] is None:
            out.append(head + "had not finished an epoch.")
            continue
        gain = "" if _missing(x["nds"]) or _missing(x["budget_nds"]) else f" ({100 * (x['nds'] - x['budget_nds']):+.2f})"
        out.append(head + (f"trained {x['epoch']} epoch{'s' if x['epoch'] != 1 else ''} ({x['core_min']:.1f}): NDS "
                           f"{NDS_COLUMN.cell(x['nds'])} against `{x['budget_of']}`'s {NDS_COLUMN.cell(x['budget_nds'])} "
                           f"at its end{gain}."))
    if out:  # the reading is biased toward a run read at its end, and says so
        out.append("- An epoch before a run's last is at the constant lr, not annealed: its NDS understates what "
                   "that budget gives with its own decayed last epoch.")
    return [*out, ""] if out else []


def _curve_lines(pilots: list[dict]) -> list[str]:
    """The shape pilots' NDS by epoch, each epoch's core-seconds and the running core-minutes beside it."""
    landed = [p for p in pilots if p.get("status") == "landed" and p.get("curve")]
    if not landed:
        return []
    epochs = sorted({pt["epoch"] for p in landed for pt in p["curve"] if pt["epoch"] is not None})
    head, rows = ["epoch"], []
    for p in landed:
        head += [f"`{p['name']}` NDS", "core-s", "core-min so far"]
    running = {p["name"]: 0.0 for p in landed}
    by_epoch = {p["name"]: {pt["epoch"]: pt for pt in p["curve"]} for p in landed}
    known = {p["name"]: True for p in landed}
    for e in epochs:
        row = [str(e)]
        for p in landed:
            pt = by_epoch[p["name"]].get(e)
            if pt is None:
                row += ["", "", ""]
                continue
            if pt["core_s"] is None:
                known[p["name"]] = False
            else:
                running[p["name"]] += pt["core_s"]
            so_far = f"{running[p['name']] / 60:.1f}" if known[p["name"]] else "-"
            row += [NDS_COLUMN.cell(pt["nds"]), _f(pt["core_s"], 0), so_far]
        rows.append(row)
    paused = ["pauses taken out" if p.get("pauses_taken_out") else "no pause record: pauses counted"
              for p in landed]
    return [("NDS by epoch (validation history) and the core-seconds of each epoch's training (wall seconds × torch "
             "threads from the log's \"epoch N done in X s\"; validations left out; "
             + ", ".join(f"`{p['name']}`: {w}" for p, w in zip(landed, paused))
             + "; a shared machine's load inflates them):"), "",
            _table(head, rows), ""]


def _scratch_lines(s: dict) -> list[str]:
    scratch, fine, lo = s["scratch"], s["finetuned"], s["lo"]
    rows = [_record_cells(r, SCRATCH_COLUMNS, label) for r, label in (
        (scratch, f"`{scratch['name']}` (from scratch, pilot, 1 seed)"),
        (fine, f"`{fine['name']}` (fine-tuned from lo's pretrain, zoo seed 0)"),
        (lo, f"`{lo['name']}` (the control: lo continued as long, zoo seed 0)"))]
    lines = ["## Fine-tuned against from scratch", "",
             (f"`full_cs` trained from scratch for the pretrain's and the fine-tune's epochs together "
              f"({schedule.PRETRAIN_EPOCHS} + {schedule.FINETUNE_EPOCHS}), beside its fine-tuned twin and lo; "
              "Δ to lo in parentheses; epochs are each run's own (the fine-tuned two start from lo's pretrain). "
              "The check of issue 23's protocol: do the two rank the same against lo?"), "",
             _table(["run", "epochs", *(c.label for c in SCRATCH_COLUMNS)], rows), ""]
    spread = s["spread"]
    have_spread = len(spread["full_cs"]["seeds"]) >= 2 and len(spread["lo"]["seeds"]) >= 2
    for c in SCRATCH_COLUMNS:
        r = s["ranking"][c.key]
        ft, sc = (x.get("delta", {}).get(c.key) for x in (fine, scratch))
        if ft is None or sc is None:
            lines.append(f"- {c.label}: not compared yet (a record is missing, or on other data).")
            continue
        same = "rank the same against lo" if r["same_side"] else "rank differently against lo"
        text = (f"- {c.label}: fine-tuned − lo {c.scale * ft:+.{c.digits}f}, from scratch − lo "
                f"{c.scale * sc:+.{c.digits}f}: they {same}")
        if not have_spread or r["yardstick"] is None:
            text += f"; {ONE_SEED_NOISE}."
        else:
            y = f"{c.scale * r['yardstick']:.{c.digits}f}"

            def side(b: bool) -> str:
                return "beyond" if b else "within"
            text += (f"; the fine-tuned gap is {side(r['finetuned_beyond'])} the seed spread std_full_cs + std_lo "
                     f"= {y}, the from-scratch gap {side(r['scratch_beyond'])} it (one seed: full_cs's spread "
                     "stands in for its own)")
            if not r["same_side"]:
                text += (" — **they rank differently beyond the seed spread**." if r["finetuned_beyond"] and
                         r["scratch_beyond"] else ", so the different ranking is not beyond the seed spread.")
            else:
                text += "."
        lines.append(text)
    lines += _stale_lines([scratch])
    return [*lines, ""]


def render_pilot(p: dict) -> list[str]:
    """The report's sections "Pilot (issue 23's open choices)" and "Fine-tuned against from scratch"."""
    by_key = {q.key: q for q in PILOT_QUESTIONS}
    lines = ["## Pilot (issue 23's open choices)", "",
             (f"Short runs that settle the budgeted protocol's open choices (docs/design.md §1 \"Budgeted protocol\"), "
              f"read from their committed records in `{p['pilot_dir']}/` (the last validation's val_metrics.json), "
              "beside the committed val_metrics.json of the zoo run each is read against. NDS, mAP and AP in %, "
              "errors in the devkit's units; Δ to the reference in parentheses. Each pilot is one seed: its Δ "
              "is read against the reference variant's seed std once the zoo holds two or more of its seeds."), ""]
    for d in p["questions"]:
        if d["key"] in by_key:
            lines += _pilot_question_lines(by_key[d["key"]], d)
    if p.get("scratch"):
        lines += _scratch_lines(p["scratch"])
    return lines
