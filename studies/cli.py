"""`bench study partition-ratio | epsilon | field` on the command line (light: the work is
imported on use)."""

from __future__ import annotations

import argparse
import sys

from benchmark import executors, schema
from benchmark.cli_values import (
    int_csv,
    named_csv,
    of_kind,
    output_folder,
    seed,
    show_progress,
)
from benchmark.errors import BenchError
from benchmark.schema import plain_name

# name -> (default agent, field, low, high, log): the paper's two knobs.
STUDIES = {
    "partition-ratio": ("skill-fs", "skill_ratio", 0.1, 0.9, False),
    "epsilon": ("skill-fs-dl", "epsilon", 1e-3, 1.0, True),
}
DEFAULT_PROTOCOLS = "4-skills,1_1,2_2"


def _protocols(text: str) -> list[str]:
    """--protocols: comma-separated, so a composed protocol is written 1_1 ("1,1" read as the
    protocols '1' and '1' was refused as a repeat)."""
    if any(item.strip().isdigit() for item in text.split(",")):
        raise argparse.ArgumentTypeError(
            f"{text!r:.80}: protocols are comma-separated here, so write a composed protocol "
            "with '_' (1_1 for 1,1)")
    return named_csv(text)


def _preset(text: str) -> str:
    """--preset: a plain name, refused as one (it becomes part of the study's name)."""
    try:
        return plain_name(text, "--preset")
    except BenchError as error:
        raise argparse.ArgumentTypeError(str(error)) from None


def _common(parser: argparse.ArgumentParser) -> None:
    from studies.storage import DEFAULT_STORAGE

    parser.add_argument("--preset", default="cpu", type=_preset,
                        help="training budget per trial: smoke, cpu, paper or prototype "
                        "(default cpu; the output names the preset used)")
    parser.add_argument("--protocols", type=_protocols, default=_protocols(DEFAULT_PROTOCOLS),
                        help="comma-separated protocols of the objective; 1_1 for 1,1 "
                        f"(default {DEFAULT_PROTOCOLS})")
    parser.add_argument("--seeds", type=int_csv, default=[0],
                        help="comma-separated training seeds per trial (default 0)")
    parser.add_argument("--storage", default=DEFAULT_STORAGE,
                        help=f"Optuna storage URL or a journal file path (default "
                        f"{DEFAULT_STORAGE})")
    parser.add_argument("--study-name",
                        help="resume a study by its name (default from the search)")
    parser.add_argument("--n-trials", type=of_kind("--n-trials", schema.Trials), default=10,
                        help="trials in this invocation (default 10)")
    parser.add_argument("--timeout", type=of_kind("--timeout", schema.Positive),
                        help="seconds per worker (with an engine: no trial starts after that)")
    parser.add_argument("--workers", type=int,
                        help="local processes (default 1; with --executor ray or slurm the "
                        "engine runs as many trials at once as it has room for)")
    parser.add_argument("--pruner", default="wilcoxon",
                        help="wilcoxon, median, none or threshold:LOW")
    parser.add_argument("--sampler-seed", type=seed, default=0,
                        help="seed of the TPE sampler (default 0)")
    parser.add_argument("--threads", type=int, default=1, help="torch threads per worker")
    parser.add_argument("--tracking-uri", help="MLflow store (default sqlite:///mlflow.db)")
    parser.add_argument("--work-dir", type=output_folder, default=".bench",
                        help="datasets and checkpoints (default .bench)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    executors.add_arguments(parser)  # --executor local|ray|slurm: where the trials run


def register(commands: argparse._SubParsersAction) -> None:
    """Adds `bench study` to the command line."""
    study = commands.add_parser("study", help="Optuna searches over an agent config field")
    kinds = study.add_subparsers(dest="study_kind", required=True,
                                 parser_class=type(study))
    for name, (agent, field, low, high, log) in STUDIES.items():
        sub = kinds.add_parser(name, help=f"search {field} of {agent} "
                               f"({'log ' if log else ''}{low} .. {high})")
        sub.add_argument("--agent", default=agent,
                         help=f"the agent whose {field} is searched (default {agent})")
        sub.add_argument("--low", type=float, default=low,
                         help=f"lowest value tried (default {low})")
        sub.add_argument("--high", type=float, default=high,
                         help=f"highest value tried (default {high})")
        sub.set_defaults(field=field, log=log)
        _common(sub)
    generic = kinds.add_parser("field", help="search any numeric config field of an agent")
    generic.add_argument("--agent", required=True, help="a registered agent (bench agents)")
    generic.add_argument("--field", required=True,
                         help="a numeric config field of that agent (bench agents lists them)")
    generic.add_argument("--low", type=float, required=True, help="lowest value tried")
    generic.add_argument("--high", type=float, required=True, help="highest value tried")
    generic.add_argument("--log", action="store_true", help="sample on a log scale")
    _common(generic)
    study.set_defaults(handler=_command_study)


def _command_study(args: argparse.Namespace) -> None:
    from studies.space import search_space
    from studies.study import run_study

    options = executors.options_from(args)
    space = search_space(args.agent, args.field, args.low, args.high, args.log)
    kind = args.study_kind if args.study_kind in STUDIES else args.field
    name = args.study_name or f"{kind}-{args.agent}-{args.preset}"
    result = run_study(space, args.preset, args.protocols,
                       args.seeds, args.storage, name, args.tracking_uri,
                       args.n_trials, args.timeout, 1 if args.workers is None else args.workers,
                       executors.work_dir(args), args.pruner, args.sampler_seed, args.threads,
                       show_progress(args), options)
    print(f"study {result.study_name} (preset {result.preset}): {result.trials} trials in the "
          f"storage; MLflow parent run {result.parent_run_id}")
    if result.best_value is None:
        print("no trial completed yet")
        return
    params = ", ".join(f"{k} = {v:.6g}" for k, v in result.best_params.items())
    print(f"best validation success {100 * result.best_value:.1f} %: {params}")
    if result.tied:
        print(f"warning: all {result.tied} completed trials tied at "
              f"{100 * result.best_value:.1f} %: the search tells the values apart nowhere; "
              "this 'best' is only the first trial (more seeds, protocols or a larger preset "
              "may separate them)", file=sys.stderr)
