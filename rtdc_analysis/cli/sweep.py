"""``rtdc-analysis sweep``: run a parameter grid (simulations, closed loops) on dask, resumably."""
from __future__ import annotations

import pathlib

HELP = "run a grid of simulations (or closed-loop checks) in parallel; safe to restart"

DESCRIPTION = """\
Run every combination of parameters listed in a small TOML file - for example
cell radius, Young's modulus and cell viscosity - on several processes at
once (a local dask cluster with --workers processes, 2 by default), or on a
running dask cluster (--scheduler tcp://host:8786; its workers must see OUT).

Each finished run is saved at once in OUT/runs/ (one file per run, written
completely or not at all); OUT/logs/ has one log per run. If the sweep stops -
a crash, a kill, a reboot - run the same command again: finished runs are
skipped and only the missing ones are computed. Runs that fail (a simulation
that does not converge, a cell that does not fit) are recorded with the
reason and never stop the sweep; --retry-failed runs them again.

At the end all runs are collected into OUT/store.h5, the reference-curve
store (every measure over time and channel position per parameter set, with
the parameters and the code version), for 'rtdc-analysis charts' or pandas:
    from rtdc_analysis.store import ReferenceStore
    ReferenceStore("OUT/store.h5").curves()

A config names one of the package's runners (simulate, developed_flow, closedloop,
analytic_passage). It cannot run other code: a runner written as module:function
runs only if you allow exactly that function with --allow-runner. The local
cluster (scheduler, workers, dashboard) listens on 127.0.0.1 only.

Ready grids: rtdc_analysis/configs/seed_grid.toml (the paper's 110 runs), passage_library.toml
(the library of `fit --method library`),
closedloop_grid.toml (closed-loop accuracy). Config format: see
'python -c "import rtdc_analysis.sweep as s; help(s)"'.
"""


def add_arguments(parser) -> None:
    parser.add_argument("config", metavar="CONFIG", help="sweep grid (.toml), or the name of a "
                        "bundled grid: seed_grid, closedloop_grid")
    parser.add_argument("-o", "--output", required=True, metavar="OUT",
                        help="output folder (created; reused to resume)")
    parser.add_argument("--workers", type=int, default=2, metavar="N",
                        help="processes of the local cluster (default: 2)")
    parser.add_argument("--scheduler", metavar="ADDRESS",
                        help="address of a running dask scheduler instead of a local cluster; "
                        "'sync' runs everything in this process, one run after the other")
    parser.add_argument("--retry-failed", action="store_true",
                        help="run again the runs recorded as failed")
    parser.add_argument("--dry-run", action="store_true",
                        help="list the runs and what is already done; compute nothing")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    from rtdc_analysis.cli import options

    options.add_aliases(parser, {"--no-progress": "--quiet"})
    parser.add_argument("--allow-runner", action="append", default=[], metavar="MODULE:FUNCTION",
                        help="allow a config to run this function (imported and called with "
                        "the config's parameters: arbitrary code, so only for code you trust); "
                        "by default a config may name only the package's own runners "
                        "(simulate, developed_flow, closedloop, analytic_passage)")


def _config_path(name: str) -> pathlib.Path:
    path = pathlib.Path(name)
    if path.exists():
        return path
    bundled = pathlib.Path(__file__).resolve().parents[1] / "configs" / f"{path.stem}.toml"
    if bundled.exists():
        return bundled
    from rtdc_analysis.cli import CLIError

    raise CLIError(f"{name}: no such config file (bundled grids: "
                   + ", ".join(p.stem for p in bundled.parent.glob("*.toml")) + ")")


def run(args) -> int:
    from rtdc_analysis import sweep
    from rtdc_analysis.cli import CLIError

    config = sweep.load_config(_config_path(args.config))
    out = pathlib.Path(args.output)
    if args.workers < 1:
        raise CLIError("--workers must be at least 1")
    for name in sorted({r.runner for r in config.runs}):
        sweep.check_runner_allowed(name, args.allow_runner)  # also for --dry-run
    if args.dry_run:
        status = sweep.sweep_status(config, out)
        counts = status["status"].value_counts().to_dict()
        print(f"sweep {config.name}: {len(config.runs)} runs with runner {config.runner!r}; "
              + ", ".join(f"{v} {k}" for k, v in sorted(counts.items())))
        for _, row in status.iterrows():
            print(f"  {row['run_id']}  {row['status']:8s} {row['label']}")
        from rtdc_analysis.sweep_estimate import estimate_sweep_time

        print(estimate_sweep_time(config, status, args.workers))
        return 0
    if args.scheduler not in (None, "sync"):
        try:
            import distributed  # noqa: F401
        except ImportError:
            raise CLIError("a dask cluster needs dask.distributed: pip install "
                           "'rtdc-analysis[sweep]'") from None
    elif args.scheduler is None:
        try:
            import distributed  # noqa: F401
        except ImportError:
            raise CLIError("parallel sweeps need dask.distributed (pip install "
                           "'rtdc-analysis[sweep]'), or use --scheduler sync") from None
    try:
        report = sweep.run_sweep(config, out, scheduler=args.scheduler, workers=args.workers,
                                 retry_failed=args.retry_failed, progress=not args.quiet,
                                 allowed_runners=args.allow_runner)
    except RuntimeError as exc:
        raise CLIError(str(exc)) from None
    print(report.summary())
    return 0
