"""Train and evaluate registered models on one dataset under one protocol, or train on one
dataset and score on another (`RunConfig.train_dataset`; see benchmark.transfer).

Each finished model's result is written at once (atomically), so an interrupted run keeps what it
had finished; a rerun with the same configuration reuses those results unless `force`.
"""

from __future__ import annotations

import dataclasses
import json
import math
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from benchmark import registry
from benchmark.cache import cache_root, load_or_build, load_or_build_row_features
from benchmark.contracts import PROFILES, FitContext, random_fraction
from benchmark.data.base import available_adapter, require_dir
from benchmark.errors import BadInput, BenchError, check_draws
from benchmark.files import exclusive
from benchmark.interrupt import raise_if_signalled
from benchmark.predictions import PredictionWriter, preds_dir
from benchmark.protocol import canonical_field, with_overrides
from benchmark.results import (
    code_identity,
    config_key,
    git_state,
    provenance,
    result_path,
    subset_vehicle_sums,
    variant_label,
    vehicle_sums,
    write_json,
)
from benchmark.scoring import SampleScores, score_batch, summarise
from benchmark.storage import check_writable_dir
from benchmark.windowing import split_sets

# Test samples per predict call. Each sample's prediction does not depend on the batch it is in
# (the same bits at 256 and 2,048); the mixture models score faster in small batches: on 2 cores
# CS-LSTM(M) predicted 1.46x and BAT 1.87x faster at 256 than at 2,048 samples per call.
EVAL_BATCH = 256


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
    # train on another dataset (its train / val splits), score on `dataset`'s test split
    train_dataset: str | None = None
    train_data_dir: str | None = None
    train_sets: dict = field(default_factory=dict)      # dataset options of train_dataset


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


def validate(cfg: RunConfig):
    """(protocol, adapter, dataset options, per-model options) once every setting of `cfg` is
    checked; BenchError (one line) for the first bad one. Nothing is loaded or trained before."""
    if not cfg.models or not all(isinstance(m, str) and m.strip() for m in cfg.models):
        raise BenchError(f"--models {','.join(cfg.models)!r}: expected one or more comma-separated model names")
    if len(set(cfg.models)) != len(cfg.models):
        raise BenchError(f"--models {','.join(cfg.models)}: a model is named twice")
    classes = {name: registry.model(name) for name in cfg.models}
    if isinstance(cfg.seed, bool) or not isinstance(cfg.seed, int) or not 0 <= cfg.seed < 2 ** 32:
        raise BenchError(f"--seed {cfg.seed}: expected an integer in 0..{2 ** 32 - 1}")
    fraction = cfg.train_fraction
    if not isinstance(fraction, int | float) or not math.isfinite(fraction) or not 0 < fraction <= 1:
        raise BenchError(f"--train-fraction {fraction}: expected a number in (0, 1]")
    check_draws(cfg.n_boot)
    if cfg.profile not in PROFILES:
        raise BenchError(f"--profile {cfg.profile}: expected one of {', '.join(PROFILES)}")
    adapter = available_adapter(cfg.dataset)
    base = registry.protocol(cfg.protocol).validate()
    proto_sets, data_options, model_options = sort_overrides(cfg.sets, cfg.models, adapter, base)
    protocol = with_overrides(base, proto_sets)
    adapter.check_protocol(protocol)
    adapter.check_options(data_options)
    for name, cls in classes.items():
        cls.check_options(model_options[name])
    check_writable_dir(cfg.out)
    return protocol, adapter, data_options, model_options


def load_splits(name, adapter, data_dir, options, protocol, cfg):
    """(splits, cache meta) of one dataset under `protocol`; every split must have samples."""
    tracks, index, meta = load_or_build(adapter, data_dir, options, protocol,
                                        rebuild=cfg.rebuild_cache, progress=cfg.progress)
    check_usable(tracks, index, meta, protocol, adapter)
    splits = split_sets(tracks, index, protocol)
    for split_name, split in splits.items():
        if len(split) == 0:
            raise BenchError(f"dataset '{name}': the {split_name} split has no samples under {protocol.name}")
    return splits, meta


def check_train_fraction(cfg: RunConfig, train_split) -> None:
    kept = int(round(cfg.train_fraction * len(train_split)))
    if kept < 1:
        raise BenchError(f"--train-fraction {cfg.train_fraction:g} keeps {kept} of the {len(train_split)} "
                         f"training samples; the smallest usable fraction here is "
                         f"{0.5 / len(train_split):.2g}")


def prepare(cfg: RunConfig):
    """(protocol, adapter, dataset options, per-model options, splits, cache meta)."""
    protocol, adapter, data_options, model_options = validate(cfg)
    splits, meta = load_splits(cfg.dataset, adapter, cfg.data_dir, data_options, protocol, cfg)
    check_train_fraction(cfg, splits["train"])
    return protocol, adapter, data_options, model_options, splits, meta


@dataclass
class Prepared:
    """What `run` needs: the protocol, per-model options and, for training and for testing, the
    splits, the cache meta and the dataset options (the same objects when not a transfer run)."""

    protocol: object
    model_options: dict
    train_splits: dict
    train_meta: dict
    train_options: dict
    splits: dict
    meta: dict
    options: dict
    transfer: bool
    adapter: object = None
    train_adapter: object = None


def train_dataset_options(sets: dict, adapter, name: str) -> dict:
    """--train-set pairs: dataset options of the training dataset only."""
    valid = tuple(adapter.option_names)
    for key in sets:
        if key not in valid:
            raise BenchError(f"--train-set {key}: not a {name} option (valid: {', '.join(valid) or 'none'}); "
                             "protocol fields and model options go to --set and apply to both datasets")
    return dict(sets)


def validate_transfer(cfg: RunConfig):
    """(protocol, test adapter, test dataset options, per-model options, training adapter, training
    dataset options) of a transfer run once every setting is checked and the pair is bridgeable;
    BenchError (one line) otherwise. Nothing is read or simulated."""
    from benchmark.transfer import check_bridgeable

    protocol, test_adapter, options, model_options = validate(cfg)
    train_adapter = available_adapter(cfg.train_dataset)
    train_options = train_dataset_options(cfg.train_sets, train_adapter, cfg.train_dataset)
    try:
        train_adapter.check_options(train_options)
    except BenchError as exc:           # an adapter names its options as --set; these came as --train-set
        raise BenchError(str(exc).replace("--set ", "--train-set ", 1)) from None
    check_bridgeable(protocol, (cfg.train_dataset, train_adapter, cfg.train_data_dir, train_options),
                     (cfg.dataset, test_adapter, cfg.data_dir, options))
    train_adapter.check_protocol(protocol)
    if cfg.train_data_dir is not None or train_adapter.needs_data_dir:
        require_dir(cfg.train_data_dir, "--train-data-dir")
    return protocol, test_adapter, options, model_options, train_adapter, train_options


def prepare_run(cfg: RunConfig) -> Prepared:
    """Prepared for a plain run, or for a transfer run after checking that the pair is bridgeable
    (before any data is read or simulated)."""
    if cfg.train_dataset is None:
        if cfg.train_data_dir is not None or cfg.train_sets:
            raise BenchError("--train-data-dir / --train-set need --train-dataset")
        protocol, adapter, options, model_options, splits, meta = prepare(cfg)
        return Prepared(protocol, model_options, splits, meta, options, splits, meta, options, False, adapter,
                        adapter)
    protocol, test_adapter, options, model_options, train_adapter, train_options = validate_transfer(cfg)
    train_splits, train_meta = load_splits(cfg.train_dataset, train_adapter, cfg.train_data_dir, train_options,
                                           protocol, cfg)
    check_train_fraction(cfg, train_splits["train"])
    splits, meta = load_splits(cfg.dataset, test_adapter, cfg.data_dir, options, protocol, cfg)
    same = cfg.train_dataset == cfg.dataset and train_meta["fingerprint"] == meta["fingerprint"]
    if same:
        print(f"note: the training and test data are the same ({cfg.dataset}, fingerprint {meta['fingerprint']}): "
              "a plain run")
    return Prepared(protocol, model_options, train_splits, train_meta, train_options, splits, meta, options,
                    not same, test_adapter, train_adapter)


def run(cfg: RunConfig) -> list[dict]:
    """Fit and score every model of `cfg`; return the result dicts (also written under cfg.out)."""
    for name in cfg.models:
        registry.model(name)                      # fail on a bad name before any work
    prep = prepare_run(cfg)
    protocol = prep.protocol
    results = []
    for name in cfg.models:
        key, path = planned(cfg, name, protocol, prep.adapter, prep.meta["fingerprint"], prep.model_options[name],
                            training_side(prep))
        old = finished(path, key)
        if old is not None and not cfg.force:
            print(f"{name}: reusing {path} (same configuration and code; --force to redo)")
            results.append(old)
            continue
        results.append(run_model(cfg, name, prep, key, path))
    return results


def planned(cfg: RunConfig, name: str, protocol, adapter, fingerprint: str, options: dict,
            train: tuple | None = None) -> tuple[str, Path]:
    """(configuration key, result path) of model `name` in `cfg`: what `run` writes and checks. For a
    transfer run, `train` = (training data fingerprint, training adapter): both datasets, both
    fingerprints and both adapters' code are in the key, and the training dataset in the file name."""
    code = code_identity(registry.model(name), adapter)
    draft = {"model": name, "dataset": cfg.dataset, "protocol": protocol.to_dict(), "profile": cfg.profile,
             "seed": cfg.seed, "variant": variant_label(options, cfg.train_fraction)}
    if train is None:
        key = config_key(name, cfg.dataset, protocol.to_dict(), cfg.profile, cfg.seed, fingerprint, options,
                         cfg.train_fraction, code)
        return key, result_path(cfg.out, draft)
    train_fp, train_adapter = train
    code = code | {"train_adapter": str(getattr(train_adapter, "version", "1"))}
    key = config_key(name, [cfg.train_dataset, cfg.dataset], protocol.to_dict(), cfg.profile, cfg.seed,
                     [train_fp, fingerprint], options, cfg.train_fraction, code)
    draft |= {"train_dataset": cfg.train_dataset, "train_data_fingerprint": train_fp}
    return key, result_path(cfg.out, draft)


def training_side(prep: Prepared) -> tuple | None:
    """`planned`'s `train` argument for `prep`: None unless it is a transfer run."""
    return (prep.train_meta["fingerprint"], prep.train_adapter) if prep.transfer else None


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


def training_key(cfg: RunConfig, name: str, prep: Prepared) -> str:
    """The configuration key of the training side of one model (the key of the plain run on the
    training dataset): it names the checkpoint directory, so a model trained on A is trained once,
    whether it is then scored on A or on another dataset (or probed by `bench analyze`)."""
    return config_key(name, cfg.train_dataset if prep.transfer else cfg.dataset, prep.protocol.to_dict(),
                      cfg.profile, cfg.seed, prep.train_meta["fingerprint"], prep.model_options[name],
                      cfg.train_fraction, code_identity(registry.model(name), prep.train_adapter))


def checkpoint_dir(name: str, key: str) -> Path:
    """The directory of model `name`'s training checkpoints for training key `key`."""
    return cache_root() / "checkpoints" / f"{name}-{key}"


def fitted_model(cfg: RunConfig, name: str, prep: Prepared):
    """(predictor fitted on the training splits, training splits, test-side splits, the training set
    used, fit seconds); a finished training of the same configuration is resumed, not redone."""
    cls = registry.model(name)
    protocol, options = prep.protocol, prep.model_options[name]
    workdir = checkpoint_dir(name, training_key(cfg, name, prep))
    if cfg.force and workdir.exists():          # --force redoes the training too, not only the scoring
        shutil.rmtree(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    # the runner cuts the training split to cfg.train_fraction, the same way for every model
    ctx = FitContext(protocol=protocol, profile=cfg.profile, device=cfg.device, seed=cfg.seed,
                     workdir=workdir, progress=cfg.progress, train_fraction=1.0, options=options)
    predictor = cls(ctx)
    train_splits = with_row_features(predictor, prep.train_splits, protocol, prep.train_meta, cfg)
    splits = with_row_features(predictor, prep.splits, protocol, prep.meta, cfg) if prep.transfer else train_splits
    train = random_fraction(train_splits["train"], cfg.train_fraction, cfg.seed)
    start = time.perf_counter()
    predictor.fit(train, train_splits["val"])
    return predictor, train_splits, splits, train, time.perf_counter() - start


def lock_path(name: str, key: str) -> Path:
    """The lock file of model `name`'s training for training key `key` (beside its checkpoints)."""
    workdir = checkpoint_dir(name, key)
    return workdir.parent / f"{workdir.name}.lock"


def training_lock(cfg: RunConfig, name: str, prep: Prepared):
    """The lock (a context manager) that a process holds while it fits or scores model `name` of
    `cfg`: entering raises InUse while another process holds it (a second sweep over the same grid)."""
    what = f"{name} on {cfg.dataset}, seed {cfg.seed} ({cfg.profile})"
    return exclusive(lock_path(name, training_key(cfg, name, prep)), what)


def run_model(cfg, name, prep: Prepared, key, path) -> dict:
    """Fit (or resume) and score model `name`, write its result at `path`, under `training_lock`."""
    with training_lock(cfg, name, prep):
        return _run_model(cfg, name, prep, key, path)


def _run_model(cfg, name, prep: Prepared, key, path) -> dict:
    git_state()                       # the commit of the code as it starts, for the provenance
    cls = registry.model(name)
    protocol, options = prep.protocol, prep.model_options[name]
    predictor, train_splits, splits, train, train_seconds = fitted_model(cfg, name, prep)
    # a stop asked for as the training ended (its last step or evaluation) ends the run here: the
    # finished training is in its checkpoint, and a rerun scores it
    raise_if_signalled(f"{name}: stopped by {{by}} as its training finished; the training is saved: run the "
                            "same command again to score it")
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
        "model_report": predictor.report(),
        "variant": variant_label(options, cfg.train_fraction),
        "dataset": cfg.dataset, "data_fingerprint": prep.meta["fingerprint"], "data_dir": cfg.data_dir,
        "protocol": protocol.to_dict(), "profile": cfg.profile, "seed": cfg.seed,
        "device": cfg.device, "train_fraction": cfg.train_fraction,
        "horizons_s": protocol.horizons_s,
        "samples": {"train": len(train_splits["train"]), "val": len(train_splits["val"]),
                    "test": len(splits["test"]), "train_used": len(train)},
        "splits": summarise(scores, protocol, n_boot=cfg.n_boot, seed=cfg.seed),
        "train_seconds": round(train_seconds, 3), "eval_seconds": round(eval_seconds, 3),
        "code": code_identity(cls, registry.dataset(cfg.dataset)),
        "per_vehicle": vehicle_sums(scores, protocol),
        "per_vehicle_subsets": subset_vehicle_sums(scores, protocol),
        "training": predictor.training_report(),
        "provenance": provenance(),
        "predictions": preds_dir(path).name,
    }
    if prep.transfer:       # fitted on train_dataset's train / val splits, scored on dataset's test split
        result["code"]["train_adapter"] = str(getattr(prep.train_adapter, "version", "1"))
        result |= {"train_dataset": cfg.train_dataset, "train_data_fingerprint": prep.train_meta["fingerprint"],
                   "train_data_dir": cfg.train_data_dir, "train_data_options": prep.train_options,
                   "data_options": prep.options}
    write_json(path, result)
    return result
