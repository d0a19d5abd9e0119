"""`sec-hpo study`: launch, resume, list, inspect and export Optuna studies (hpo.studies).

Every subcommand takes --storage URL (default: $SEC_HPO_STORAGE, else an SQLite file sec_hpo.db
in the working directory); the same database opens in optuna-dashboard
(`optuna-dashboard sqlite:///sec_hpo.db`). Parsing only: each handler calls the library
(hpo.studies.engine to run, hpo.studies.results to read), imported when the command runs.
"""
from __future__ import annotations

import argparse
from pathlib import Path

from hpo.cli.options import add_executor_options, add_storage_option, add_worker_options, device
from hpo.cli.running import run_guarded, serve

PARAMS_NOTE = "Agent studies sample lr_decay_duration (the decay's length as a fraction of the steps left after " \
              "lr_decay_start) and final_lr_ratio (final_learning_rate / learning_rate) in place of the run " \
              "file's lr_decay_end and final_learning_rate, so that every sampled range is fixed; trial params " \
              "(params_*) use the sampled names, run files and the config_* columns of export the fields'."


def register(subparsers) -> None:
    parser = subparsers.add_parser(
        "study", help="hyperparameter studies: launch, resume, list, status, trials, export, best",
        description="Optuna studies over the DDPG + SEC hyperparameters (or the grid PI's gains), run by "
                    "parallel worker processes on one database. A study is defined by a YAML file under "
                    "studies/search/ (format: README, 'Study definition files'). " + PARAMS_NOTE)
    commands = parser.add_subparsers(dest="study_command", metavar="SUBCOMMAND", required=True)

    launch = commands.add_parser("launch", help="create a study from a definition file and run it",
                                 description="Create the study, then run worker processes until --trials "
                                             "trials have finished (COMPLETE or PRUNED).")
    launch.add_argument("definition", metavar="STUDY.yaml", help="study definition file")
    launch.add_argument("--name", help="study name (default: the file's stem)")
    launch.add_argument("--trials", type=int, help="finished trials to reach (default: the file's)")
    launch.add_argument("--workers", type=int, help="worker processes (default: the file's)")
    launch.add_argument("--enqueue-paper", action="store_true",
                        help="run the paper's best configuration (pi: the authors' gains) as the first trial")
    launch.add_argument("--create-only", action="store_true",
                        help="create the study and run nothing (`study worker` processes or `resume` do)")
    launch.set_defaults(func=run_launch)

    resume = commands.add_parser("resume", help="continue a study (after a kill, or with a larger --trials)",
                                 description="Fail and re-queue stale trials (dead workers), then run to the "
                                             "budget. The definition is re-read from the file the study was "
                                             "launched from; a changed search space or objective is refused.")
    resume.add_argument("name", help="study name")
    resume.add_argument("--trials", type=int, help="finished trials to reach (default: the definition's)")
    resume.add_argument("--workers", type=int, help="worker processes (default: the definition's)")
    resume.add_argument("--definition", metavar="STUDY.yaml", help="read the definition from this file")
    resume.add_argument("--force", action="store_true", help="adopt a changed definition")
    resume.set_defaults(func=run_resume)

    listing = commands.add_parser("list", help="every study of the storage: benchmark, method, budget, trials "
                                               "per state, best value")
    listing.set_defaults(func=run_list)

    worker = commands.add_parser("worker", help="run trials of an existing study in this process (cluster nodes)",
                                 description="Take trials of the study until its budget is reached; start and "
                                             "stop one on any node at any time (SIGTERM fails the running trial "
                                             "and re-queues it). The storage must be shared, e.g. PostgreSQL.")
    worker.add_argument("name", help="study name")
    add_worker_options(worker)
    worker.set_defaults(func=run_worker)

    status = commands.add_parser("status", help="trial counts, best trial, running and stale trials")
    status.add_argument("name", help="study name")
    status.set_defaults(func=run_status)

    trials = commands.add_parser("trials", help="the best complete trials: value, seed, state, params",
                                 description="The K complete trials of highest value, best first. " + PARAMS_NOTE)
    trials.add_argument("name", help="study name")
    trials.add_argument("--top", type=int, default=10, metavar="K", help="how many trials (default: 10)")
    trials.set_defaults(func=run_trials)

    export = commands.add_parser("export", help="write the trials table (params, resolved config, values, "
                                                "intermediate values, seeds, durations)",
                                 description="One row per trial: state, value, seed, durations, retry origin, "
                                             "params_* (as sampled), config_* (every setting the trial ran "
                                             "with, fixed and default ones included, by the run file's names), "
                                             "attr_* (user attrs) and step_* (intermediate values). " + PARAMS_NOTE)
    export.add_argument("name", help="study name")
    export.add_argument("--format", required=True, choices=("csv", "parquet"), help="file format")
    export.add_argument("--out", help="output file (default: NAME_trials.FORMAT)")
    export.set_defaults(func=run_export)

    best = commands.add_parser("best", help="write the best trial's configuration as a run file",
                               description="Agents: a run file that `sec-hpo train --config` and seed sweeps "
                                           "read. pi: the gains under `config`.")
    best.add_argument("name", help="study name")
    best.add_argument("--out", required=True, metavar="config.yaml", help="output file")
    best.set_defaults(func=run_best)

    for sub in (launch, resume):
        add_executor_options(sub)
    for sub in (launch, resume, worker, listing, status, trials, export, best):
        add_storage_option(sub)


def run_launch(args: argparse.Namespace) -> int:
    from hpo.studies import engine

    name = args.name if args.name is not None else Path(args.definition).stem
    workers_device = device(args)
    return run_guarded(lambda: engine.launch(args.definition, name=name, storage_url=args.storage,
                                             trials=args.trials, workers=args.workers,
                                             enqueue_paper=args.enqueue_paper, executor=args.executor,
                                             scheduler=args.scheduler, create_only=args.create_only,
                                             device=workers_device),
                       name, args.storage)


def run_resume(args: argparse.Namespace) -> int:
    from hpo.studies import engine

    workers_device = device(args)
    return run_guarded(lambda: engine.resume(args.name, storage_url=args.storage, trials=args.trials,
                                             workers=args.workers, definition_path=args.definition,
                                             force=args.force, executor=args.executor, scheduler=args.scheduler,
                                             device=workers_device),
                       args.name, args.storage)


def run_worker(args: argparse.Namespace) -> int:
    from hpo.execution import storage
    from hpo.studies import engine, results

    workers_device = device(args)

    def start():
        url = storage.resolve_url(args.storage)
        engine.serve(url, args.name, index=args.index, device=workers_device)
        return results.status(args.name, storage_url=url)
    return serve(start, "study", args.name)


def run_status(args: argparse.Namespace) -> int:
    from hpo.studies import results
    print(results.status(args.name, storage_url=args.storage).text())
    return 0


def run_list(args: argparse.Namespace) -> int:
    from hpo.studies import results
    summaries = results.list_studies(storage_url=args.storage)
    studies = [summary for summary in summaries if summary.method != "sweep"]
    sweeps = [summary.name for summary in summaries if summary.method == "sweep"]
    print("\n".join(summary.line() for summary in studies) if studies else "no studies")
    if sweeps:
        print(f"and {len(sweeps)} sweep{'s' if len(sweeps) > 1 else ''} ({', '.join(sweeps[:5])}"
              f"{', ...' if len(sweeps) > 5 else ''}): see `sec-hpo sweep list`")
    return 0


def run_trials(args: argparse.Namespace) -> int:
    from hpo.studies import results
    trials = results.top_trials(args.name, args.top, storage_url=args.storage)
    print(results.trials_text(trials) if trials else f"study {args.name} has no complete trial yet")
    return 0


def run_export(args: argparse.Namespace) -> int:
    from hpo.studies import results
    path = results.export(args.name, fmt=args.format, out=args.out, storage_url=args.storage)
    print(f"wrote {path}")
    return 0


def run_best(args: argparse.Namespace) -> int:
    from hpo.studies import results
    path = results.best(args.name, out=args.out, storage_url=args.storage)
    print(f"wrote {path}")
    return 0
