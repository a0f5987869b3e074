"""The `bench` command line. Bad input is one line on stderr and exit code 2, a failed worker
process one line and exit code 1; never a traceback."""

from __future__ import annotations

import argparse
import contextlib
import errno
import json
import os
import select
import signal
import sys
from pathlib import Path

# Before torch is first imported (its OpenMP reads these once, when it loads): threads that
# finish a parallel region sleep instead of spinning for their next one. Spinning threads of
# two `bench` processes on the same cores take each other's time (measured: `bench perf
# contention`); a user's own setting wins. Not for `bench perf`, which measures the machine
# alone: sleeping threads wake late, and a 2-thread CPV-full step took 0.083 s with PASSIVE
# against 0.060 s with OpenMP's default on the quiet machine (medians of 15 steps; two processes
# side by side: 0.13 s against 0.20 s). With one thread per worker, bench run's default, the
# policy changes nothing.
if sys.argv[1:2] != ["perf"]:
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

from benchmark import executors, schema
from benchmark.cli_values import (
    batch_size_csv,
    csv_items,
    int_csv,
    named_csv,
    output_file,
    output_folder,
    seed,
    show_progress,
)
from benchmark.errors import DISK_FULL, BenchError, Terminated, one_line

# Exit codes (a BenchError carries its own): 0 done; 2 bad input or a broken artefact, refused
# (BenchError); 1 the input was accepted but a worker process of --workers N raised or was
# killed (WorkerFailed), as argparse and most tools keep 2 for usage errors and 1 for any other
# failure, so a script can tell "fix the command" from "look at the worker's log, rerun";
# 130 interrupted (Ctrl-C); 128+N ended by signal N (SIGTERM: 143); 141 quietly, the reader of
# the output gone (`bench agents | head`: a shell's code for SIGPIPE). An OSError that reaches
# main is a path the system refused: 2 where the path given cannot name a file here (too
# long, a loop, a file where a folder must be), else 1 (the disk full, permission lost mid-run).
PATH_REFUSALS = frozenset({errno.ENAMETOOLONG, errno.ELOOP, errno.ENOTDIR, errno.EISDIR})


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # argparse's own usage errors: one line, exit 2
        raise BenchError(f"{self.prog}: {message}")

    def _get_values(self, action: argparse.Action, arg_strings: list[str]):
        # Every value of every flag and argument, by kind: an empty one is refused, where it
        # would silently mean the default (`report --preset=`, `--tracking-uri=`) or the
        # current folder (`run --map-set=`). The one place: no flag needs a type for it.
        if not isinstance(action, argparse._SubParsersAction) and any(
                not text.strip() for text in arg_strings):
            name = "/".join(action.option_strings) or action.dest
            self.error(f"argument {name}: must not be empty, got {arg_strings!r:.80}")
        return super()._get_values(action, arg_strings)


def _build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="bench", description="SKILL-Bench: multi-task imitation learning.")
    commands = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    run = commands.add_parser("run", help="train and evaluate a suite, tracked in MLflow")
    run.add_argument("--suite", required=True,
                     help="built-in suite name or a .toml file")
    run.add_argument("--preset",
                     help=f"{_preset_names()} (default: the suite's; a navigation suite may "
                          "carry its own)")
    run.add_argument("--agents", type=named_csv,
                     help="comma-separated subset of the suite's agents")
    run.add_argument("--seeds", type=int_csv, help="comma-separated seeds")
    run.add_argument("--tracking-uri",
                     help="MLflow store (default sqlite:///mlflow.db)")
    run.add_argument("--work-dir", type=output_folder,
                     default=".bench", help="datasets and checkpoints (default .bench)")
    run.add_argument("--device", help="cpu or cuda (default: the preset's)")
    run.add_argument("--force", action="store_true", help="rerun units already FINISHED")
    run.add_argument("--observation",
                     help="image or symbolic (default: suite, then preset)")
    run.add_argument("--threads", type=int,
                     help="torch CPU threads per worker (default: the cores left per worker)")
    run.add_argument("--workers", type=int,
                     help="units run at once, each in its own process (default: one per "
                          "core, as far as there are units)")
    run.add_argument("--map-set", type=Path,
                     help="navigation suites: the folder of map_server maps for the "
                          "real-maps protocol (default .bench/maps, as `bench maps import`)")
    run.add_argument("--no-progress", action="store_true",
                     help="no progress bars (they are shown only on a terminal anyway)")
    executors.add_arguments(run)  # --executor local|ray|slurm and the engines' options

    commands.add_parser("agents", help="list registered agents and their config fields")
    commands.add_parser("suites", help="list built-in suites, presets and protocols")

    data = commands.add_parser("data", help="make or inspect datasets")
    data_commands = data.add_subparsers(dest="data_command", required=True, parser_class=_Parser)
    make = data_commands.add_parser("make", help="generate a dataset (cached by config hash)")
    make.add_argument("--samples", type=int, default=50_000,
                      help="demonstrations to generate (default 50000)")
    make.add_argument("--min-skills", type=int, default=1,
                      help="fewest skills in a task (default 1)")
    make.add_argument("--max-skills", type=int, default=3,
                      help="most skills in a task (default 3)")
    make.add_argument("--style", default="reference", help="expert style: reference or clean")
    make.add_argument("--seed", type=seed, default=0, help="generation seed (default 0)")
    make.add_argument("--root", type=output_folder, default=".bench/data",
                      help="folder of cached datasets (default .bench/data)")
    make.add_argument("--workers", type=int, default=2,
                      help="generator processes (default 2)")
    make.add_argument("--force", action="store_true", help="rebuild even when cached")
    make.add_argument("--no-progress", action="store_true",
                      help="no progress bars (they are drawn only on a terminal anyway)")
    info = data_commands.add_parser("info", help="summarise a dataset folder")
    info.add_argument("path", type=Path, help="a dataset folder (under .bench/data)")
    info.add_argument("--json", action="store_true", help="print the summary as JSON")

    _add_eval_parser(commands)

    analyze = commands.add_parser("analyze", help="analyses of tracked runs")
    analyses = analyze.add_subparsers(dest="analysis", required=True, parser_class=_Parser)
    disentangle = analyses.add_parser(
        "disentanglement", help="probe and decoder tests of a SKILL run's latent parts")
    disentangle.add_argument("--run", required=True, help="MLflow run id of a SKILL unit")
    disentangle.add_argument("--tracking-uri", help="MLflow store (default sqlite:///mlflow.db)")
    disentangle.add_argument("--demonstrations", type=int, default=2500,
                             help="demonstrations the probes see (default 2500)")
    disentangle.add_argument("--held-out", type=int, default=500,
                             help="of those, held out to score the probes (default 500)")

    perf = commands.add_parser("perf", help="benchmarks (speed and memory)")
    perf_commands = perf.add_subparsers(dest="perf_command", required=True, parser_class=_Parser)
    for name, text in (("env", "env steps/s, resets/s, expert and dataset speed"),
                       ("train", "training samples/s vs a bare torch loop"),
                       ("eval", "evaluation episodes/s of the six protocols")):
        sub = perf_commands.add_parser(name, help=text)
        sub.add_argument("--output", type=output_file,
                         default=f"perf-results/{name}.json",
                         help=f"JSON report file (default perf-results/{name}.json)")
        sub.add_argument("--quick", action="store_true", help="smaller sizes, seconds")
        if name == "train":
            sub.add_argument("--agents", type=csv_items,
                             help="comma-separated agents (default all)")
            # schema.PRECISIONS and 'both' (perf_harness.measured_precisions), spelt out so
            # that parsing does not import torch.
            sub.add_argument("--precision", choices=("auto", "float32", "bfloat16", "both"),
                             default="auto", help="train steps in this precision, harness and "
                             "bare loop alike; both: side by side; auto (default): both where "
                             "this CPU runs bfloat16 fast, float32 alone elsewhere")
            sub.add_argument("--accelerations", type=named_csv,
                             default=["plain", "channels-last"],
                             help="comma-separated steps to compare (benchmark.acceleration; "
                                  "default plain,channels-last: before and after)")
            sub.add_argument("--batch-sizes", type=batch_size_csv,
                             help="comma-separated batch sizes to time each step at (default "
                                  "256, 32 with --quick), the same samples per repeat")
    contention = perf_commands.add_parser(
        "contention", help="two `bench run` side by side against one alone, per wait policy")
    contention.add_argument("--output", type=output_file,
                            default="perf-results/contention.json",
                            help="JSON report file (default perf-results/contention.json)")
    contention.add_argument("--scenarios", type=named_csv, default=["unit", "suite"],
                            help="comma-separated: unit (one unit), suite (the smoke suite); "
                                 "default both")
    contention.add_argument("--policies", type=named_csv, default=["PASSIVE", "ACTIVE"],
                            help="comma-separated OpenMP wait policies (default both)")
    _register_extensions(commands)
    return parser


def _add_eval_parser(commands: argparse._SubParsersAction) -> None:
    evaluate = commands.add_parser(
        "eval", help="evaluate a tracked unit's weights again, without retraining",
        description="Evaluate a unit run's weights on chosen protocols and episode counts; "
                    "logged as a child run of that run, with the unit's metric keys.",
        epilog="examples:\n  bench eval 3f2a... --episodes 100\n"
               "  bench eval 3f2a... --protocols 4-skills 1,1 --episodes 4-skills=200 1,1=50\n"
               "  bench eval 3f2a... --checkpoint best\n"
               "  bench eval 3f2a... --set step_caps.16=1100   # a longer step cap\n"
               "  bench eval .bench/checkpoints/KEY.pt   # an unfinished unit's checkpoint",
        formatter_class=argparse.RawDescriptionHelpFormatter)
    evaluate.add_argument("run",
                          help="MLflow run id of a unit, or a work-folder checkpoint KEY.pt")
    evaluate.add_argument("--checkpoint", default="last",
                          help="last (artifact checkpoint.pt, default), best (best.pt, of a "
                               "unit validated during training) or a checkpoint file")
    evaluate.add_argument("--protocols", nargs="+", metavar="PROTOCOL",
                          help="protocols to evaluate, space-separated (default: the run's)")
    evaluate.add_argument("--episodes", nargs="+", metavar="N|PROTOCOL=N",
                          help="episodes: N for every protocol, PROTOCOL=N for one (default: "
                               "the run's own counts)")
    evaluate.add_argument("--set", nargs="+", metavar="KEY=VALUE", dest="overrides",
                          help="evaluation settings replacing the run's, as a preset's [eval] "
                               "names them: step_caps.16=1100, greedy=true, "
                               "criterion=ordered, seed=3")
    evaluate.add_argument("--tracking-uri",
                          help="MLflow store (default sqlite:///mlflow.db)")
    evaluate.add_argument("--work-dir", type=output_folder, default=".bench",
                          help="datasets (default .bench; the run's dataset is rebuilt there "
                               "if missing)")
    evaluate.add_argument("--device", default="cpu",
                          help="cpu or cuda (default cpu)")
    evaluate.add_argument("--threads", type=int,
                          help="torch CPU threads (default: as torch sets them; the unit's own "
                               "thread count repeats its numbers exactly)")
    evaluate.add_argument("--no-progress", action="store_true", help="no progress bars")


def _register_extensions(commands: argparse._SubParsersAction) -> None:
    """Subcommands that live downstream of the harness (reports, studies, the UI): each
    module adds its parser and sets ``handler``."""
    from benchmark.navigation import cli as navigation_cli
    from reports import cli as report_cli
    from studies import cli as study_cli

    navigation_cli.register(commands)
    report_cli.register(commands)
    report_cli.register_ui(commands)
    study_cli.register(commands)


def _preset_names() -> str:
    """The built-in presets, read from presets.toml without importing the harness."""
    import tomllib
    from importlib import resources

    text = (resources.files("benchmark") / "suites" / "presets.toml").read_text()
    return ", ".join(sorted(tomllib.loads(text)))


def _with_map_set(suite, preset, map_set: Path | None):
    """The preset with --map-set as its evaluation's map set, for suites of an environment
    whose protocols read one (``Environment.with_map_set``: navigation's real maps)."""
    from benchmark.environments import environment_names, get_environment
    from benchmark.suites import preset_on_map_set

    if map_set is None:
        return preset
    chosen = preset_on_map_set(suite.environment, preset, map_set)
    if chosen is None:
        readers = [name for name in environment_names()
                   if get_environment(name).with_map_set({}, map_set) is not None]
        raise BenchError(f"--map-set is for {' or '.join(readers) or 'no'} suites; suite "
                         f"{suite.name!r} is {suite.environment}")
    if not map_set.is_dir():
        raise BenchError(f"--map-set {map_set}: no such folder (bench maps import --map-set "
                         f"{map_set} FILE.yaml makes one)")
    return chosen


def _command_run(args: argparse.Namespace) -> None:
    from benchmark.runner import AUTO, run_suite
    from benchmark.suites import load_suite, preset_for
    from reports.console import next_commands, print_summary

    suite = load_suite(args.suite)
    preset = _with_map_set(suite, preset_for(suite, args.preset, args.observation),
                           args.map_set)
    # The engine is checked (installed, reachable) before anything is written or submitted.
    executor = executors.make_executor(executors.options_from(args))
    summary = run_suite(suite, preset, tracking_uri=args.tracking_uri, agents=args.agents,
                        seeds=args.seeds, work_dir=executors.work_dir(args), force=args.force,
                        device=args.device,
                        progress=show_progress(args),
                        workers=AUTO if args.workers is None else args.workers,
                        threads=AUTO if args.threads is None else args.threads,
                        executor=executor)
    print_summary(summary, f"{suite.name} / {preset.name}", suite.agents, suite.protocols,
                  next_commands(args.suite, preset.name, args.tracking_uri))


def _command_agents(_: argparse.Namespace) -> None:
    from benchmark.agents import agent_config_fields, available_agents

    for name in available_agents():
        print(name)
        for field_name, type_name, default in agent_config_fields(name):
            print(f"  {field_name}: {type_name} = {default!r}")


def _command_suites(_: argparse.Namespace) -> None:
    from benchmark.environments import environment_names, get_environment
    from benchmark.suites import builtin_presets, builtin_suites, load_preset, load_suite

    for name in builtin_suites():
        suite = load_suite(name)
        print(f"suite {name}: agents {', '.join(suite.agents)}; seeds {list(suite.seeds)}; "
              f"preset {suite.preset}")
    for name in builtin_presets():
        print(f"preset {name}: {load_preset(name).description}")
    for environment in environment_names():
        protocols = get_environment(environment).protocols
        print(f"protocols ({environment}): " + ", ".join(protocols))


def _command_data(args: argparse.Namespace) -> None:
    from benchmark.data.dataset import DatasetConfig, make_dataset

    if args.data_command == "make":
        from benchmark.machine import check_counts

        check_counts(workers=args.workers)  # a pool of 100,000 hangs
        config = DatasetConfig(num_samples=args.samples, min_skills=args.min_skills,
                               max_skills=args.max_skills, expert_style=args.style,
                               seed=args.seed)
        folder, reused = make_dataset(config, args.root, workers=args.workers, force=args.force,
                                      progress=show_progress(args))
        print(f"{'reused' if reused else 'built'} {folder}")
        return
    from benchmark.data.stats import dataset_summary, format_summary

    summary = dataset_summary(args.path)
    print(json.dumps(summary, indent=2) if args.json else format_summary(summary))


def _command_perf(args: argparse.Namespace) -> None:
    if args.perf_command == "env":
        from benchmark.perf import perf_env

        perf_env(args.output, quick=args.quick)
        return
    if args.perf_command == "contention":
        from benchmark.perf_contention import perf_contention

        perf_contention(args.output, args.scenarios, args.policies)
        return
    from benchmark.perf_harness import perf_eval, perf_train

    if args.perf_command == "train":
        if args.agents:
            from benchmark.agents import get_agent

            for name in args.agents:
                get_agent(name)  # an unknown name is a one-line error before any timing
        from benchmark.acceleration import check_acceleration

        for acceleration in args.accelerations:
            check_acceleration(acceleration)
        perf_train(args.output, quick=args.quick, agents=args.agents, precision=args.precision,
                   accelerations=tuple(args.accelerations),
                   batch_sizes=tuple(args.batch_sizes) if args.batch_sizes else None)
    else:
        perf_eval(args.output, quick=args.quick)


def _command_analyze(args: argparse.Namespace) -> None:
    from benchmark.analyze import analyse_run
    from skill.analysis import AnalysisSettings

    # Each flag has the bound of its key in a preset's [analysis], the pair the table's rule.
    settings = {"demonstrations": schema.flag("--demonstrations", args.demonstrations,
                                              schema.ANALYSIS["demonstrations"]),
                "held_out": schema.flag("--held-out", args.held_out, schema.ANALYSIS["held_out"])}
    AnalysisSettings.from_dict(settings, "bench analyze --demonstrations/--held-out")
    metrics = analyse_run(args.run, args.tracking_uri, settings)
    for key, value in metrics.items():
        print(f"{key}: {value:.4g}")


def _command_eval(args: argparse.Namespace) -> None:
    from benchmark.evaluate import EpisodeRequest, SettingOverrides, evaluate_run, summary_lines
    from benchmark.machine import check_counts
    from benchmark.runner import resolve_device, torch_threads

    request = EpisodeRequest.parse(args.episodes)
    overrides = SettingOverrides.parse(args.overrides)
    device = str(resolve_device(args.device))
    check_counts(threads=args.threads)
    import torch

    with torch_threads(args.threads or torch.get_num_threads()):
        result = evaluate_run(args.run, args.tracking_uri, args.checkpoint, args.protocols,
                              request, args.work_dir, device,
                              progress=show_progress(args), overrides=overrides)
    print("\n".join(summary_lines(result)))


COMMANDS = {"analyze": _command_analyze, "eval": _command_eval, "run": _command_run,
            "agents": _command_agents, "suites": _command_suites, "data": _command_data,
            "perf": _command_perf}


def _exit_on_sigterm(signum: int, _frame: object) -> None:
    # Terminated (a SystemExit) unwinds like Ctrl-C: MLflow runs end KILLED, scratch is removed.
    raise Terminated(signum)


def _raise_the_dropped_signal(_signum: int, _frame: object) -> None:
    if _dropped_interrupts:
        _dropped_interrupts.clear()
        raise KeyboardInterrupt
    raise Terminated(signal.SIGTERM)


def _redeliver_a_dropped_signal(unraisable) -> None:
    """A SIGTERM or Ctrl-C that arrives while a finaliser runs (a __del__, a weakref callback:
    SQLAlchemy and multiprocessing have them) raises Terminated or KeyboardInterrupt there,
    and Python drops what a finaliser raises (seen in CI, for both: the run or study then
    finished, exit 0). It is raised again 10 ms later, outside the finaliser."""
    if isinstance(unraisable.exc_value, Terminated | KeyboardInterrupt):
        if isinstance(unraisable.exc_value, KeyboardInterrupt):
            _dropped_interrupts.append(True)
        signal.setitimer(signal.ITIMER_REAL, 0.01)
        return
    _previous_unraisablehook(unraisable)


_dropped_interrupts: list[bool] = []


_previous_unraisablehook = sys.__unraisablehook__


def install_signal_handlers() -> None:
    """SIGTERM ends `bench` like Ctrl-C does (see ``_exit_on_sigterm``), and either ends it even
    when it lands in a finaliser."""
    signal.signal(signal.SIGTERM, _exit_on_sigterm)
    signal.signal(signal.SIGALRM, _raise_the_dropped_signal)
    global _previous_unraisablehook
    if sys.unraisablehook is not _redeliver_a_dropped_signal:  # main() runs again in tests
        _previous_unraisablehook = sys.unraisablehook
        sys.unraisablehook = _redeliver_a_dropped_signal


def run() -> int:
    """The `bench` command (and `python -m benchmark.cli`): this process's SIGTERM handling, then
    ``main``, whose answer ends the process. Tests call ``main`` in their own process and keep
    its signal handlers."""
    install_signal_handlers()
    code = main(answer_ends_the_process=True)
    _forget_the_caught_interrupt()
    return code


def _forget_the_caught_interrupt() -> None:
    """A KeyboardInterrupt that passed through code Python ran from a string (dataclasses,
    namedtuple and the like build their functions so; a Ctrl-C landing in a lazy import meets
    one) leaves the interpreter marked as interrupted, even though ``main`` caught it. Python
    then ends the process by SIGINT after its exit instead of with main's code (seen in CI:
    exit -2 after "interrupted", in 2 of the last 6 runs). Each run of a string resets
    that mark, so running an empty one clears it; nothing can raise it again afterwards,
    since late signals are ignored by then."""
    exec("")  # an empty string: only its reset of the mark is wanted


def _ignore_late_signals() -> None:
    """Once main has answered (its work done or stopped, its line printed), a SIGINT or
    SIGTERM has nothing left to stop: it is ignored, and the exit code stays the answer's. Left
    to Python, one landing during the interpreter's exit ended the process by the signal with
    no line, or (dropped in a finaliser, then redelivered by a timer that outlived its handler)
    by SIGALRM."""
    for signum in (signal.SIGINT, signal.SIGTERM, signal.SIGALRM):
        signal.signal(signum, signal.SIG_IGN)


def main(argv: list[str] | None = None, answer_ends_the_process: bool = False) -> int:
    """The command ``argv`` (default: this process's); its exit code. ``run`` says that the
    process only exits once main has answered (late signals are then ignored)."""
    try:
        args = _build_parser().parse_args(argv)
        handler = getattr(args, "handler", None) or COMMANDS[args.command]
        handler(args)
        sys.stdout.flush()  # here, not at the exit: a reader gone is then seen below
    except BenchError as error:
        print(f"error: {one_line(str(error))}", file=sys.stderr)
        return error.exit_code
    except OSError as error:  # a path flag or file of any kind: one line, not a traceback
        if _output_reader_gone(error):
            return 141
        # A copy names its source first; the disk that is full is its destination's.
        named = error.filename2 if error.filename2 and error.errno in DISK_FULL else (
            error.filename)
        where = f"{named}: " if named else ""
        print(f"error: {one_line(where + (error.strerror or str(error)))}", file=sys.stderr)
        return 2 if error.errno in PATH_REFUSALS else 1
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except Terminated as ended:
        print("terminated (SIGTERM)", file=sys.stderr)
        return int(ended.code)
    finally:
        if answer_ends_the_process:
            _ignore_late_signals()
        _cancel_redelivery()
    return 0


def _output_reader_gone(error: OSError) -> bool:
    """Whether ``error`` is the reader of our output having closed it (`bench agents | head`):
    no one is left to tell, so bench stops quietly, as other commands in a pipe do. What is
    still held for the output is dropped, so that Python's exit does not report it again. A
    broken pipe elsewhere (to a worker) leaves the output writable, and is reported."""
    if not isinstance(error, BrokenPipeError):
        return False
    try:
        output = sys.stdout.fileno()
    except (AttributeError, ValueError, OSError):  # replaced by a stream without a file
        return False
    poller = select.poll()
    poller.register(output, select.POLLOUT)
    if not any(events & select.POLLERR for _, events in poller.poll(0)):
        return False  # POLLERR: a pipe whose reader has closed it
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, output)
    os.close(devnull)
    return True


def _cancel_redelivery() -> None:
    """No dropped signal is raised again once main has answered: the one it caught (the
    redelivered one, or another) already ended the command, and a second, raised during the
    interpreter's exit, would end the process by SIGINT after its one line."""
    with contextlib.suppress(ValueError):  # not the main thread: no timer was set from here
        signal.setitimer(signal.ITIMER_REAL, 0)
    _dropped_interrupts.clear()


if __name__ == "__main__":
    sys.exit(run())
