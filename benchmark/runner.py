"""Train and evaluate registered models on one dataset under one protocol.

Each finished model's result is written at once (atomically), so an interrupted run keeps what it
had finished; a rerun with the same configuration reuses those results unless `force`.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from benchmark import registry
from benchmark.cache import cache_root, load_or_build, load_or_build_row_features
from benchmark.contracts import FitContext, random_fraction
from benchmark.errors import BadInput, BenchError
from benchmark.predictions import PredictionWriter, preds_dir
from benchmark.protocol import canonical_field, with_overrides
from benchmark.results import (
    code_identity,
    config_key,
    provenance,
    result_path,
    variant_label,
    vehicle_sums,
    write_json,
)
from benchmark.scoring import SampleScores, score_batch, summarise
from benchmark.windowing import split_sets

EVAL_BATCH = 2048


@dataclass
class RunConfig:
    models: list
    dataset: str
    data_dir: str | None = None
    protocol: str = "deo2018"
    sets: dict = field(default_factory=dict)
    seed: int = 0
    profile: str = "quick"
    device: str = "cpu"
    out: Path = Path("runs")
    rebuild_cache: bool = False
    progress: bool = True
    train_fraction: float = 1.0
    n_boot: int = 200
    force: bool = False


def sort_overrides(sets: dict, models: list, adapter, protocol):
    """Split `--set` pairs into (protocol, dataset, {model: options}) or raise naming the bad key."""
    protocol_fields = {f.name for f in dataclasses.fields(protocol)}
    proto, data, per_model = {}, {}, {m: {} for m in models}
    for key, value in sets.items():
        if "." in key:
            prefix, option = key.split(".", 1)
            targets = [m for m in models if m == prefix or m.startswith(prefix + "-")]
            if not targets:
                raise BenchError(f"--set {key}: no model in this run is named '{prefix}' ({', '.join(models)})")
            for m in targets:
                per_model[m][option] = value
        elif canonical_field(key) in protocol_fields:
            proto[key] = value
        elif key in adapter.option_names:
            data[key] = value
        else:
            valid = sorted(protocol_fields | set(adapter.option_names))
            raise BenchError(f"--set {key}: not a protocol field, a {adapter.name} option or MODEL.option; "
                             f"valid keys: {', '.join(valid)}")
    return proto, data, per_model


def evaluate(predictor, test, protocol, progress=True, writer=None) -> tuple[SampleScores, float]:
    """Score `predictor` on every test sample; stream the predictions into `writer` if given."""
    from tqdm import tqdm

    start = time.perf_counter()
    parts = []
    batches = test.batches(EVAL_BATCH)
    total = -(-len(test) // EVAL_BATCH)
    for batch in tqdm(batches, total=total, desc=f"evaluating {predictor.name}", disable=not progress):
        pred = predictor.predict(batch)
        parts.append(score_batch(pred, batch, protocol))
        if writer is not None:
            writer.add(pred, batch)
    return SampleScores.concatenate(parts), time.perf_counter() - start


def check_usable(tracks, index, meta, protocol, adapter):
    """BadInput naming the source file of a recording that yields no sample.

    Adapters whose files are short scenes by design (CommonRoad) set `allow_unusable_recordings`:
    such recordings are then named in a warning instead.
    """
    import sys

    with_samples = set(np.unique(np.asarray(tracks.recording)[np.asarray(index.row)]).tolist())
    for number, info in sorted(meta["recordings"].items(), key=lambda kv: int(kv[0])):
        if int(number) in with_samples:
            continue
        what = (f"no usable vehicle: none has {protocol.min_past_rows + 1} rows ({protocol.min_past_rows} "
                "frames of history) and a later frame")
        source = info.get("source", f"recording {number}")
        if not adapter.allow_unusable_recordings or not with_samples:
            raise BadInput(source, what)
        print(f"bench: warning: {source}: {what}; it adds no sample", file=sys.stderr)


def prepare(cfg: RunConfig):
    """(protocol, adapter, dataset options, per-model options, splits, cache meta)."""
    adapter = registry.dataset(cfg.dataset)
    if not adapter.available:
        raise BenchError(f"dataset '{cfg.dataset}' is not available: {adapter.unavailable_reason}")
    base = registry.protocol(cfg.protocol)
    proto_sets, data_options, model_options = sort_overrides(cfg.sets, cfg.models, adapter, base)
    protocol = with_overrides(base, proto_sets)
    tracks, index, meta = load_or_build(adapter, cfg.data_dir, data_options, protocol,
                                        rebuild=cfg.rebuild_cache, progress=cfg.progress)
    check_usable(tracks, index, meta, protocol, adapter)
    splits = split_sets(tracks, index, protocol)
    for name, split in splits.items():
        if len(split) == 0:
            raise BenchError(f"dataset '{cfg.dataset}': the {name} split has no samples under {protocol.name}")
    return protocol, adapter, data_options, model_options, splits, meta


def run(cfg: RunConfig) -> list[dict]:
    """Fit and score every model of `cfg`; return the result dicts (also written under cfg.out)."""
    for name in cfg.models:
        registry.model(name)                      # fail on a bad name before any work
    protocol, adapter, data_options, model_options, splits, meta = prepare(cfg)
    results = []
    for name in cfg.models:
        key, path = planned(cfg, name, protocol, adapter, meta["fingerprint"], model_options[name])
        old = finished(path, key)
        if old is not None and not cfg.force:
            print(f"{name}: reusing {path} (same configuration and code; --force to redo)")
            results.append(old)
            continue
        results.append(run_model(cfg, name, protocol, model_options[name], splits, meta, key, path))
    return results


def planned(cfg: RunConfig, name: str, protocol, adapter, fingerprint: str, options: dict) -> tuple[str, Path]:
    """(configuration key, result path) of model `name` in `cfg`: what `run` writes and checks."""
    key = config_key(name, cfg.dataset, protocol.to_dict(), cfg.profile, cfg.seed, fingerprint, options,
                     cfg.train_fraction, code_identity(registry.model(name), adapter))
    draft = {"model": name, "dataset": cfg.dataset, "protocol": protocol.to_dict(), "profile": cfg.profile,
             "seed": cfg.seed, "variant": variant_label(options, cfg.train_fraction)}
    return key, result_path(cfg.out, draft)


def finished(path: Path, key: str) -> dict | None:
    """The stored result at `path` if it has configuration key `key` (else None: it is to be run)."""
    if not path.exists():
        return None
    try:
        old = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None
    return old if isinstance(old, dict) and old.get("config_key") == key else None


def with_row_features(predictor, splits: dict, protocol, meta: dict, cfg) -> dict:
    """The splits with the row features `predictor` declares attached (built once, then cached)."""
    specs = predictor.row_feature_specs()
    if not specs:
        return splits
    tracks = splits["train"].tracks
    features = {spec.name: load_or_build_row_features(meta["cache_dir"], tracks, protocol, spec,
                                                      rebuild=cfg.rebuild_cache, progress=cfg.progress)
                for spec in specs}
    return {name: split.with_row_features(features) for name, split in splits.items()}


def run_model(cfg, name, protocol, options, splits, meta, key, path) -> dict:
    cls = registry.model(name)
    workdir = cache_root() / "checkpoints" / f"{name}-{key}"
    if cfg.force and workdir.exists():          # --force redoes the training too, not only the scoring
        shutil.rmtree(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    # the runner cuts the training split to cfg.train_fraction, the same way for every model
    ctx = FitContext(protocol=protocol, profile=cfg.profile, device=cfg.device, seed=cfg.seed,
                     workdir=workdir, progress=cfg.progress, train_fraction=1.0, options=options)
    predictor = cls(ctx)
    splits = with_row_features(predictor, splits, protocol, meta, cfg)
    train = random_fraction(splits["train"], cfg.train_fraction, cfg.seed)
    start = time.perf_counter()
    predictor.fit(train, splits["val"])
    train_seconds = time.perf_counter() - start
    writer = PredictionWriter(preds_dir(path), len(splits["test"]))
    try:
        scores, eval_seconds = evaluate(predictor, splits["test"], protocol, cfg.progress, writer)
        writer.close()
    except BaseException:
        writer.abort()
        raise
    result = {
        "kind": "bench-result", "schema": 1, "config_key": key,
        "model": name, "model_description": cls.description, "model_options": options,
        "variant": variant_label(options, cfg.train_fraction),
        "dataset": cfg.dataset, "data_fingerprint": meta["fingerprint"], "data_dir": cfg.data_dir,
        "protocol": protocol.to_dict(), "profile": cfg.profile, "seed": cfg.seed,
        "device": cfg.device, "train_fraction": cfg.train_fraction,
        "horizons_s": protocol.horizons_s,
        "samples": {s: len(v) for s, v in splits.items()} | {"train_used": len(train)},
        "splits": summarise(scores, protocol, n_boot=cfg.n_boot, seed=cfg.seed),
        "train_seconds": round(train_seconds, 3), "eval_seconds": round(eval_seconds, 3),
        "code": code_identity(cls, registry.dataset(cfg.dataset)),
        "per_vehicle": vehicle_sums(scores, protocol),
        "training": predictor.training_report(),
        "provenance": provenance(),
        "predictions": preds_dir(path).name,
    }
    write_json(path, result)
    return result
