"""The `bench` command line."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from benchmark import registry
from benchmark.contracts import PROFILES
from benchmark.errors import BenchError, UnknownName, check_draws
from benchmark.interrupt import Interrupted
from benchmark.storage import check_writable_dir

DEFAULT_DATASET = "sim-us101"


def parse_sets(pairs) -> dict:
    out = {}
    for pair in pairs or []:
        if "=" not in pair:
            raise BenchError(f"--set {pair}: expected key=value")
        key, value = pair.split("=", 1)
        out[key.strip()] = value.strip()
    return out


def no_results(runs) -> BenchError:
    """The error of a command that reads stored results from a directory holding none (raised at
    once, by `require_runs_dir`, when `runs` is missing or is a file)."""
    from benchmark.results import require_runs_dir

    require_runs_dir(runs)
    return BenchError(f"{runs}: no result files (*.json written by `bench run`)")


def check_device(device: str):
    """BenchError unless `device` is cpu, or cuda / cuda:N naming a CUDA device torch sees."""
    kind, _, index = device.partition(":")
    if device == "cpu":
        return
    if kind != "cuda" or (":" in device and not index.isdigit()):
        raise BenchError(f"--device {device}: expected cpu or cuda[:N]")
    import torch
    if not torch.cuda.is_available():
        raise BenchError(f"--device {device}: torch reports no CUDA device on this machine")
    count = torch.cuda.device_count()
    if index and int(index) >= count:
        raise BenchError(f"--device {device}: torch sees {count} CUDA device(s), cuda:0..cuda:{count - 1}")


DEFAULT_RUN_SETS = {"test_stride": "10"}


def default_jobs() -> int:
    """Worker processes of the default run: two one-thread workers on a machine with two cores or
    more (on 2 cores they finish the six models about a third sooner than one two-thread process)."""
    from benchmark.sweep import cores

    return min(2, cores())


def run_jobs(cfg, jobs: int) -> list[dict]:
    """The models of `cfg` in `jobs` worker processes, through the sweep's local executor."""
    from benchmark.sweep import run_in_workers

    unsupported = [flag for flag, on in (("--force", cfg.force), ("--rebuild-cache", cfg.rebuild_cache),
                                         ("--train-dataset", cfg.train_dataset is not None)) if on]
    if unsupported:
        raise BenchError(f"--jobs {jobs}: not with {', '.join(unsupported)} (give --jobs 1)")
    return run_in_workers(cfg, jobs, progress=cfg.progress)


def cmd_run(args):
    from benchmark.leaderboard import render_group
    from benchmark.runner import RunConfig, run

    check_device(args.device)
    sets = parse_sets(args.set)
    if args.models is None:
        # the default run is the 10-minute demo: the models that declare in_default_run, and every
        # DEFAULT_RUN_SETS value the user did not set (scoring every window of the 45-minute world
        # would take longer than the training)
        models = registry.default_models()
        sets = {**DEFAULT_RUN_SETS, **sets}
        applied = [f"--set {k}={v}" for k, v in DEFAULT_RUN_SETS.items() if sets[k] == v]
        print(f"default run: models {', '.join(models)}"
              + (f"; {', '.join(applied)} (every 10th test window; --set test_stride=1 scores every window)"
                 if applied else ""))
    else:
        models = [m.strip() for m in args.models.split(",") if m.strip()]
    cfg = RunConfig(models=models, dataset=args.dataset, data_dir=args.data_dir, protocol=args.protocol,
                    sets=sets, seed=args.seed, profile=args.profile, device=args.device,
                    out=Path(args.out), rebuild_cache=args.rebuild_cache, progress=not args.no_progress,
                    train_fraction=args.train_fraction, n_boot=args.bootstrap, force=args.force,
                    train_dataset=args.train_dataset, train_data_dir=args.train_data_dir,
                    train_sets=parse_sets(args.train_set))
    if args.jobs is not None and args.jobs < 1:
        raise BenchError(f"--jobs {args.jobs}: expected 1 or more")
    serial_only = cfg.force or cfg.rebuild_cache or cfg.train_dataset is not None
    jobs = args.jobs or (default_jobs() if args.models is None and not serial_only else 1)
    results = run_jobs(cfg, jobs) if jobs > 1 and len(models) > 1 else run(cfg)
    print(render_group(results, "md"))
    if cfg.profile == "quick":
        print("note: profile 'quick' gives every neural model the same 320-step smoke-test budget; they are far "
              "from converged. Compare architectures with --profile converge.")
    print(f"results written under {cfg.out}/")


def cmd_analyze(args):
    """`bench analyze NAME ...`: the analysis registered as NAME parses the rest of the line."""
    analysis = registry.load("analysis", args.name)
    parser = argparse.ArgumentParser(prog=f"bench analyze {args.name}", description=analysis.description)
    analysis.add_arguments(parser)
    options = parser.parse_args(args.options)
    for path in analysis().run(options):
        print(path)


def cmd_sweep(args):
    from benchmark.sweep import run_sweep, sweep_from_args

    if args.device:
        check_device(args.device)
    sweep, dry_run = sweep_from_args(args)
    run_sweep(sweep, dry_run=dry_run, progress=not args.no_progress)


def cmd_list(args):
    if args.options and args.kind != "models":
        raise BenchError(f"bench list {args.kind}: --options lists the options of models only (bench list models "
                         "--options)")
    if args.kind == "protocols":
        for name in registry.names("protocol"):
            proto = registry.protocol(name)
            print(f"{name}: {proto.description}")
            for key, value in proto.to_dict().items():
                if key not in ("name", "description"):
                    print(f"    {key} = {value}")
        return
    kind = args.kind[:-1]
    for name in registry.names(kind):
        obj = registry.load(kind, name)
        line = f"{name:<20} {obj.description}"
        if kind == "dataset" and not obj.available:
            line += f"  [unavailable: {obj.unavailable_reason}]"
        print(line)
        if args.options:
            print("\n".join(model_option_lines(name, obj)))


def model_option_lines(name: str, model_class) -> list[str]:
    """Indented lines under a model of `bench list models --options`: each option it declares, what
    it takes and its help."""
    declared = model_class.declared_options()
    if declared is None:
        return ["    options not declared: --set values are passed on unchecked"]
    if not declared:
        return ["    no options"]
    width = max(map(len, declared))
    return [f"    options (--set {name}.KEY=VALUE):"] + [
        f"      {key:<{width}}  {option.describe()}" + (f"; {option.help}" if option.help else "")
        for key, option in declared.items()]


def cmd_leaderboard(args):
    from benchmark.leaderboard import folder_references, write_leaderboards
    from benchmark.results import load_results, require_runs_dir

    check_draws(args.bootstrap)
    check_writable_dir(args.out)
    asked = None if args.reference is None else [m.strip() for m in args.reference.split(",") if m.strip()]
    if asked == []:
        raise BenchError(f"--reference {args.reference!r}: expected one or more model names (MODEL[,MODEL])")
    runs = require_runs_dir(args.runs)
    results = load_results(runs)
    if not results:
        raise no_results(runs)
    references = folder_references(Path(args.out)) if args.reference is None else {}
    for path in write_leaderboards(results, Path(args.out), reference=asked, n_boot=args.bootstrap,
                                   references=references):
        print(path)


def cmd_audit(args):
    from benchmark.audit import audit, render_audit
    from benchmark.files import write_text_atomic
    from benchmark.leaderboard import group_basename, group_results
    from benchmark.results import load_results

    runs = Path(args.runs)
    out = Path(args.out or runs)
    if args.out:
        check_writable_dir(out)
    results = load_results(runs) if runs.is_dir() else []
    if not results:
        raise no_results(runs)
    audited = [(key, group, audit(group, runs)) for key, group in group_results(results).items()]
    out.mkdir(parents=True, exist_ok=True)        # once every group's predictions have been read
    for key, group, rows in audited:
        cap = (f"Convention audit on {key[0]}, protocol {key[1]}, profile {key[2]}: RMSE (m) of the stored test "
               "predictions re-scored under each switch, and its change from the run's own scoring. 'as released' = "
               "oracle maneuvers + polar error (metres and radians mixed) + window-averaged horizons.")
        for fmt in ("md", "tex"):
            path = out / f"audit__{group_basename(key)}.{fmt}"
            write_text_atomic(path, render_audit(rows, group[0]["horizons_s"], fmt, cap))
            if fmt == "md":
                print(path.read_text())
            print(path)


def cmd_rescore(args):
    from benchmark.audit import rescore_file

    check_draws(args.bootstrap)
    paths = []
    for given in args.runs:
        runs = Path(given)
        found = [runs] if runs.is_file() else sorted(runs.glob("*.json")) if runs.is_dir() else []
        if not found:
            raise no_results(runs)
        paths += found
    for path in paths:
        rescore_file(path, n_boot=args.bootstrap)
        print(f"rescored {path}")


def cmd_reproduce(args):
    from benchmark.reproduce import reproduce
    from benchmark.runner import RunConfig

    check_device(args.device)
    out = Path(args.out or f"runs/reproduce-{args.suite}")
    base = RunConfig(models=[], dataset=args.dataset, data_dir=args.data_dir, protocol=args.protocol,
                     sets=parse_sets(args.set), seed=args.seed, profile=args.profile, device=args.device, out=out,
                     progress=not args.no_progress, n_boot=args.bootstrap)
    tables = Path(args.tables or f"leaderboards/reproduce/{args.suite}")
    for path in reproduce(args.suite, base, tables, n_boot=args.bootstrap):
        print(path)


PLOT_FLAGS = {"rmse": ("runs", "split"), "curves": ("runs",), "heatmap": ("result", "sample", "rule"),
              "attention": ("result", "sample", "rule")}
REGISTERED_FIGURE_FLAGS = ("runs", "split")


def check_plot_flags(args, registered: list[str], sample_rules) -> None:
    """Refuse, in one line, a flag that figure `args.kind` would not read, and a bad --sample or --rule,
    before any result or prediction is read. `registered`: the figures of the bench.figures group."""
    flags_of = {**dict.fromkeys(registered, REGISTERED_FIGURE_FLAGS), **PLOT_FLAGS}
    takes = flags_of[args.kind]
    for flag in ("runs", "split", "result", "sample", "rule"):
        if getattr(args, flag) is not None and flag not in takes:
            readers = sorted(kind for kind, flags in flags_of.items() if flag in flags)
            raise BenchError(f"bench plot {args.kind}: --{flag} is read by {', '.join(readers)} only "
                             f"(bench plot {args.kind} takes {', '.join('--' + f for f in takes)})")
    if args.sample is not None and args.rule is not None:
        raise BenchError("bench plot: --sample picks the sample, --rule picks one for you; give one of them")
    if args.sample is not None and args.sample < 0:
        raise BenchError(f"--sample {args.sample}: expected a sample index >= 0")
    if args.rule is not None and args.rule not in sample_rules:
        raise UnknownName("sample rule", args.rule, list(sample_rules))


def cmd_plot(args):
    from benchmark import plots
    from benchmark.leaderboard import group_basename, group_results
    from benchmark.predictions import load_predictions
    from benchmark.results import load_results, read_result

    figures = registry.names("figure")          # registered by model packages (bench.figures)
    if args.kind not in ("rmse", "curves", "heatmap", "attention", *figures):
        raise UnknownName("figure", args.kind, ["rmse", "curves", "heatmap", "attention", *figures])
    check_plot_flags(args, figures, plots.PICK_RULES)
    out = Path(args.out)
    check_writable_dir(out)
    written = []
    if args.kind in ("rmse", "curves", *figures):
        runs = Path(args.runs or "runs")
        results = load_results(runs) if runs.is_dir() else []
        if not results:
            raise no_results(runs)
        split = args.split or "overall"
        out.mkdir(parents=True, exist_ok=True)
        for key, group in group_results(results).items():
            if args.kind == "rmse":
                written += plots.plot_rmse(group, out / f"rmse__{group_basename(key)}", split=split)
            elif args.kind == "curves":
                written += plots.plot_curves(group, out / f"curves__{group_basename(key)}")
            else:
                figure = registry.load("figure", args.kind)
                written += figure(group, out / f"{args.kind}__{group_basename(key)}", split=split)
    else:
        if not args.result:
            raise BenchError(f"bench plot {args.kind}: needs --result RESULT.json")
        path = Path(args.result)
        result = read_result(path)
        preds = path.parent / result.get("predictions", "")
        if not result.get("predictions") or not preds.is_dir():
            raise BenchError(f"{preds}: no stored predictions next to {path.name}")
        arrays = load_predictions(preds)
        sample = args.sample if args.sample is not None else plots.pick_sample(arrays, args.rule or "lane-change")
        stem = out / f"{args.kind}__{path.stem}__sample{sample}"
        out.mkdir(parents=True, exist_ok=True)
        proto = result["protocol"]
        if args.kind == "heatmap":
            written += plots.plot_mixture_heatmap(arrays, sample, stem, proto["name"], dataset=result["dataset"],
                                                  model=result["model"], dt_s=proto["downsample"] / proto["rate_hz"])
        else:
            written += plots.plot_attention_scene(arrays, sample, stem, proto["name"], dataset=result["dataset"],
                                                  model=result["model"])
    for p in written:
        print(p)


def cmd_perf(args):
    from benchmark.perf import run_perf

    check_device(args.device)
    for fig in run_perf(rows=args.rows, only=args.only, device=args.device):
        print(json.dumps(fig.to_dict()) if args.json else fig.text(), flush=True)


def cmd_data(args):
    if args.data_cmd == "simulate":
        from benchmark.data.sumo_sim import DEFAULT_MINUTES, simulate_new
        minutes = DEFAULT_MINUTES if args.minutes is None else args.minutes
        meta = simulate_new(args.out, minutes=minutes, seed=args.seed, progress=not args.no_progress)
        print(f"simulated {minutes:g} min (seed {args.seed}, SUMO {meta.get('sumo_version', '?')}) into {args.out}")
    elif args.data_cmd == "export":
        from benchmark.data.base import checked_adapter
        from benchmark.data.ngsim_mat import export_cslstm_mat
        from benchmark.protocol import with_overrides
        from benchmark.runner import sort_overrides

        base, sets = registry.protocol(args.protocol), parse_sets(args.set)
        for key in sets:
            if "." in key:
                raise BenchError(f"--set {key}: bench data export takes protocol fields and {args.dataset} "
                                 "options, not model options")
        fields, options, _ = sort_overrides(sets, [], registry.dataset(args.dataset), base)
        protocol = with_overrides(base, fields)
        adapter = checked_adapter(args.dataset, args.data_dir, options)
        check_writable_dir(args.out)
        data = adapter.load(args.data_dir, options, progress=not args.no_progress)
        for path in export_cslstm_mat(data, protocol, Path(args.out)):
            print(path)
    elif args.data_cmd == "stats":
        from benchmark.data.base import checked_adapter
        from benchmark.data.stats import dataset_stats, format_stats
        options = parse_sets(args.set)
        data = checked_adapter(args.dataset, args.data_dir, options).load(args.data_dir, options,
                                                                          progress=not args.no_progress)
        print(format_stats(dataset_stats(data)))
    elif args.data_cmd == "compare":
        from benchmark.data.compare import Side, compare_datasets
        a = Side(args.dataset, args.data_dir, parse_sets(args.set))
        b = Side(args.against, args.against_dir, parse_sets(args.against_set))
        _, text, written = compare_datasets(a, b, registry.protocol(args.protocol), Path(args.out),
                                            progress=not args.no_progress)
        print(text)
        for path in written:
            print(path)


def parent_parsers(protocol_default: str = "deo2018") -> dict[str, argparse.ArgumentParser]:
    """The options several commands share, declared once: 'data' (which dataset, where, --set,
    --no-progress), 'protocol', 'training' (seed, profile, device). New parsers on every call:
    subcommands share argparse actions with their parents, so a changed default would leak."""
    data = argparse.ArgumentParser(add_help=False)
    data.add_argument("--dataset", default=DEFAULT_DATASET)
    data.add_argument("--data-dir")
    data.add_argument("--set", action="append", metavar="KEY=VALUE",
                      help="protocol field, dataset option (of --dataset), or MODEL.option (repeatable)")
    data.add_argument("--no-progress", action="store_true")
    protocol = argparse.ArgumentParser(add_help=False)
    protocol.add_argument("--protocol", default=protocol_default)
    training = argparse.ArgumentParser(add_help=False)
    training.add_argument("--seed", type=int, default=0)
    training.add_argument("--profile", choices=PROFILES, default="quick")
    training.add_argument("--device", default="cpu")
    return {"data": data, "protocol": protocol, "training": training}


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="bench", description="BAT-Bench: highway trajectory prediction benchmark")
    sub = p.add_subparsers(dest="cmd", required=True)

    def experiment(protocol_default="deo2018"):
        shared = parent_parsers(protocol_default)
        return [shared["data"], shared["protocol"], shared["training"]]

    r = sub.add_parser("run", help="train and evaluate models, print paper-style tables", parents=experiment())
    r.add_argument("--models", help="comma-separated model names (default: every registered model)")
    r.add_argument("--train-dataset", help="fit the models on this dataset's train / val splits and score them "
                   "on --dataset's test split (default: --dataset)")
    r.add_argument("--train-data-dir")
    r.add_argument("--train-set", action="append", metavar="KEY=VALUE",
                   help="dataset option of --train-dataset (repeatable)")
    r.add_argument("--out", default="runs")
    r.add_argument("--train-fraction", type=float, default=1.0)
    r.add_argument("--bootstrap", type=int, default=200, help="bootstrap resamples for the 95%% interval")
    r.add_argument("--rebuild-cache", action="store_true")
    r.add_argument("--force", action="store_true", help="redo models whose results already exist")
    r.add_argument("--jobs", type=int, help="worker processes, one model each at a time, threads split between "
                   "them (default: 2 for the default run on 2+ cores, else 1); each worker trains with cores / N torch "
                   "threads, and a neural training is reproducible bit for bit at the same thread count only")
    r.set_defaults(func=cmd_run)

    an = sub.add_parser("analyze", help="a registered analysis (bench.analyses), e.g. behaviour; "
                        "`bench analyze NAME --help` for its options")
    an.add_argument("name", help="registered analysis")
    an.add_argument("options", nargs=argparse.REMAINDER, help="the analysis' own options")
    an.set_defaults(func=cmd_analyze)

    sw = sub.add_parser("sweep", help="a grid of runs (models x datasets x seeds x settings), locally or on Ray")
    sw.add_argument("file", nargs="?", help="a TOML sweep file (else the grid from the options below)")
    sw.add_argument("--models", help="comma-separated model names")
    sw.add_argument("--datasets", help="comma-separated dataset names (default sim-us101)")
    sw.add_argument("--data-dir", help="raw data directory (one dataset only)")
    sw.add_argument("--seeds", help="e.g. 0-4 or 0,1,2 (default 0)")
    sw.add_argument("--set", action="append", metavar="KEY=VALUE", help="a setting of every cell (repeatable)")
    sw.add_argument("--set-grid", action="append", metavar="KEY=V1,V2",
                    help="a setting swept over its values (repeatable; cells are the product)")
    sw.add_argument("--protocol")
    sw.add_argument("--profile")
    sw.add_argument("--device")
    sw.add_argument("--train-fraction", type=float)
    sw.add_argument("--train-dataset", help="train every cell on this dataset and score it on --datasets (as "
                    "bench run --train-dataset)")
    sw.add_argument("--train-data-dir")
    sw.add_argument("--train-set", action="append", metavar="KEY=VALUE", help="a dataset option of --train-dataset")
    sw.add_argument("--out", help="results directory (default runs, or the file's `out`)")
    sw.add_argument("--bootstrap", type=int, help="bootstrap resamples for each result's 95%% interval")
    sw.add_argument("--executor", choices=("local", "ray"), help="local process pool (default) or Ray")
    sw.add_argument("--workers", type=int, help="local worker processes (default 1)")
    sw.add_argument("--address", help="Ray cluster: auto or ray://HOST:PORT (default: a local Ray)")
    sw.add_argument("--cache-dir", help="index and checkpoint cache, on storage that every Ray node sees")
    sw.add_argument("--cpus-per-cell", type=int, help="Ray CPUs per cell (default 1 for quick, 2 otherwise)")
    sw.add_argument("--logs", help="per-cell log files (default OUT/logs)")
    sw.add_argument("--dry-run", action="store_true", help="list the cells, which are done, and cost estimates")
    sw.add_argument("--no-progress", action="store_true")
    sw.set_defaults(func=cmd_sweep)

    ls = sub.add_parser("list", help="list registered models, datasets or protocols")
    ls.add_argument("kind", choices=("models", "datasets", "protocols"))
    ls.add_argument("--options", action="store_true",
                    help="with models: each model's options (--set MODEL.key=value), what they take and their help")
    ls.set_defaults(func=cmd_list)

    lb = sub.add_parser("leaderboard", help="render stored results as Markdown and LaTeX tables")
    lb.add_argument("--runs", default="leaderboards/runs",
                    help="stored results (default: the committed ones, re-rendered in place)")
    lb.add_argument("--out", default="leaderboards")
    lb.add_argument("--reference", metavar="MODEL[,MODEL]",
                    help="add a paired comparison of every model against each MODEL, per horizon (default: per "
                    "profile from OUT/leaderboards.toml's [reference] table, if there is one)")
    lb.add_argument("--bootstrap", type=int, default=1000,
                    help="bootstrap draws for intervals over seeds and for paired comparisons")
    lb.set_defaults(func=cmd_leaderboard)

    au = sub.add_parser("audit", help="re-score stored predictions under each evaluation convention")
    au.add_argument("--runs", default="runs")
    au.add_argument("--out", help="where to write the tables (default: the runs directory)")
    au.set_defaults(func=cmd_audit)

    rs = sub.add_parser("rescore", help="recompute stored results' scores from their stored predictions")
    rs.add_argument("--runs", nargs="+", default=["runs"], metavar="PATH",
                    help="result files, or directories of them (default: runs)")
    rs.add_argument("--bootstrap", type=int, default=200)
    rs.set_defaults(func=cmd_rescore)

    rp = sub.add_parser("reproduce", help="the BAT paper's experiment suites", parents=experiment("bat2024"))
    rp.add_argument("suite", help="a suite of the bench.suites group (table1, table2, table3, threshold, fraction)")
    rp.add_argument("--out", help="results directory (default runs/reproduce-SUITE)")
    rp.add_argument("--tables", help="tables directory (default leaderboards/reproduce/SUITE)")
    rp.add_argument("--bootstrap", type=int, default=1000)
    rp.set_defaults(func=cmd_reproduce)

    pl = sub.add_parser("plot", help="figures: rmse | curves | heatmap | attention, or a registered one such as "
                        "threshold (PNG and PDF)")
    pl.add_argument("kind", help="rmse | curves | heatmap | attention | a figure of the bench.figures group")
    pl.add_argument("--runs", help="results directory (rmse, curves, registered figures; default: runs)")
    pl.add_argument("--result", help="one result JSON with stored predictions (heatmap, attention)")
    pl.add_argument("--sample", type=int, help="test sample index (heatmap, attention; default: picked by --rule)")
    pl.add_argument("--rule", help="sample choice (heatmap, attention): lane-change (default) | keep | any")
    pl.add_argument("--split", help="overall (default) | keep | merge | left | right (rmse, registered figures)")
    pl.add_argument("--out", default="plots")
    pl.set_defaults(func=cmd_plot)

    pf = sub.add_parser("perf", help="performance figures, one per line")
    pf.add_argument("--json", action="store_true")
    pf.add_argument("--rows", type=int, default=1_000_000, help="raw rows of the generated indexing input")
    pf.add_argument("--only", help="comma-separated figure groups: entry-point names of the bench.perf group "
                                   "(built in: core, immkf, neural, graph, bat)")
    pf.add_argument("--device", default="cpu", help="torch device of the model groups: cpu | cuda[:N]")
    pf.set_defaults(func=cmd_perf)

    d = sub.add_parser("data", help="dataset tools")
    dsub = d.add_subparsers(dest="data_cmd", required=True)
    sim = dsub.add_parser("simulate", help="simulate the US-101-like highway with SUMO")
    sim.add_argument("--out", required=True)
    sim.add_argument("--minutes", type=float, default=None)
    sim.add_argument("--seed", type=int, default=0)
    sim.add_argument("--no-progress", action="store_true")
    ex = dsub.add_parser("export", help="write the windowed data in another tool's format",
                         parents=[parent_parsers()["data"], parent_parsers()["protocol"]])
    ex.add_argument("--format", choices=("cslstm-mat",), required=True)
    ex.add_argument("--out", required=True)
    dsub.add_parser("stats", help="dataset report", parents=[parent_parsers()["data"]])
    cp = dsub.add_parser("compare", help="distributions that matter for prediction, dataset A against a reference B")
    cp.add_argument("--dataset", default=DEFAULT_DATASET)
    cp.add_argument("--data-dir")
    cp.add_argument("--set", action="append", metavar="KEY=VALUE", help="option of --dataset (repeatable)")
    cp.add_argument("--against", required=True, help="the reference dataset (e.g. real scenes)")
    cp.add_argument("--against-dir")
    cp.add_argument("--against-set", action="append", metavar="KEY=VALUE", help="option of --against")
    cp.add_argument("--protocol", default="deo2018", help="whose maneuver labels and lane collapse to use")
    cp.add_argument("--out", default="compare")
    cp.add_argument("--no-progress", action="store_true")
    d.set_defaults(func=cmd_data)
    return p


CACHE_COMMANDS = {"run", "sweep", "reproduce", "analyze", "data"}   # those that read or write the cache


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        if args.cmd in CACHE_COMMANDS and not getattr(args, "cache_dir", None):   # a sweep's --cache-dir: its own check
            from benchmark.cache import check_cache_root
            check_cache_root()
        args.func(args)
    except Interrupted as exc:              # stopped on request, its work saved: not an error
        print(f"bench: {exc}", file=sys.stderr)
        return exc.exit_code
    except BenchError as exc:
        print(f"bench: error: {exc}", file=sys.stderr)
        return exc.exit_code
    except BrokenPipeError:                 # output piped into `head` and closed
        sys.stderr.close()
        return 0
    except OSError as exc:                  # a folder that cannot be created or written, a full disk
        where = f"{exc.filename}: " if exc.filename else ""
        print(f"bench: error: {where}{exc.strerror or exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("bench: interrupted; finished results are kept", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
