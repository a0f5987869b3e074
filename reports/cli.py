"""`bench report` and `bench ui` on the command line (light: the work is imported on use)."""

from __future__ import annotations

import argparse
from pathlib import Path

from benchmark.cli_values import output_folder, seed, show_progress, unwritable

DEFAULT_REPS = 2000


def register(commands: argparse._SubParsersAction) -> None:
    """Adds `bench report` to the command line."""
    parser = commands.add_parser("report", help="rebuild a paper table from the tracking store")
    parser.add_argument("--suite", required=True, help="sota (Table III), ablation (Table I), "
                        "nav (Table II), any suite with runs, or the suite file "
                        "`bench run` ran")
    parser.add_argument("--tracking-uri", help="MLflow store (default sqlite:///mlflow.db)")
    parser.add_argument("--out", type=output_folder,
                        help="output folder (default bench-reports/SUITE)")
    parser.add_argument("--preset", help="report the runs of this preset (default: the preset "
                        "of the newest finished run)")
    parser.add_argument("--reps", type=int, default=DEFAULT_REPS, help="bootstrap resamples")
    parser.add_argument("--seed", type=seed, default=0, help="bootstrap seed")
    parser.add_argument("--no-mlflow", action="store_true", help="do not log a report run")
    parser.add_argument("--no-progress", action="store_true",
                        help="no progress bars (they are shown only on a terminal anyway)")
    parser.set_defaults(handler=_command_report)


def _command_report(args: argparse.Namespace) -> None:
    from reports.report import make_report
    from reports.tables import to_markdown

    out = args.out or _default_out(args.suite)
    report, written, run_id = make_report(args.suite, out, args.tracking_uri, args.preset,
                                          args.reps, args.seed, not args.no_mlflow,
                                          show_progress(args))
    print(to_markdown(report).split("\n## ")[0].rstrip())
    print(f"\nwrote {len(written)} files to {out}"
          + (f"; logged as MLflow run {run_id}" if run_id else ""))


def _default_out(suite: str) -> Path:
    """bench-reports/SUITE: the suite's name as its runs are stored (a plain name, so the
    folder stays inside bench-reports), checked as --out is."""
    from benchmark.errors import BenchError
    from benchmark.schema import plain_name
    from benchmark.suites import suite_name

    out = Path("bench-reports") / plain_name(suite_name(suite), "suite")
    reason = unwritable(out, folder=True)
    if reason:
        raise BenchError(f"report folder {out} cannot be written: {reason}; give --out")
    return out


def register_ui(commands: argparse._SubParsersAction) -> None:
    """Adds `bench ui` to the command line."""
    parser = commands.add_parser("ui", help="the MLflow UI (and Optuna dashboard) on 127.0.0.1")
    parser.add_argument("--tracking-uri", help="MLflow store (default sqlite:///mlflow.db)")
    parser.add_argument("--suite", help="print the address of this suite's experiment (a name or "
                        "a suite file)")
    parser.add_argument("--port", type=int, default=5000,
                        help="port of the MLflow UI on 127.0.0.1 (default 5000)")
    parser.add_argument("--study-storage", help="also serve optuna-dashboard on this Optuna "
                        "storage (URL or journal file), if installed")
    parser.add_argument("--dashboard-port", type=int, default=8080,
                        help="port of optuna-dashboard (default 8080)")
    parser.set_defaults(handler=_command_ui)


def _command_ui(args: argparse.Namespace) -> None:
    from reports.ui import serve

    serve(args.tracking_uri, args.suite, args.port, args.study_storage, args.dashboard_port)
