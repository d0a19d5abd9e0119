"""`sec-hpo sweep`: seed sweeps (hpo.sweeps) — run, resume, worker, status, list.

Every subcommand takes --storage URL (default: $SEC_HPO_STORAGE, else sqlite:///sec_hpo.db in the
working directory); a sweep lives in the same database as the studies. Parsing only: each handler
calls hpo.sweeps.engine (to train) or hpo.sweeps.results (to read), imported when it runs.
"""
from __future__ import annotations

import argparse
import json

from hpo.agents.schema import POPULATION_ENGINES
from hpo.cli.options import HelpFormatter, add_executor_options, add_storage_option, add_worker_options, device
from hpo.cli.running import run_guarded, serve


def register(subparsers) -> None:
    parser = subparsers.add_parser(
        "sweep", help="seed sweeps: train many seeded agents per method from one configuration",
        description="Train seeds x methods from one configuration in parallel worker processes, score every "
                    "agent on every test case of its benchmark and store it all (resumable).")
    commands = parser.add_subparsers(dest="sweep_command", metavar="SUBCOMMAND", required=True)

    run = commands.add_parser(
        "run", help="create a sweep (or add seeds to it) and train its cells",
        description="Create sweep --name, or add new --seeds to it (same configuration only), and train every "
                    "cell (configuration x method x seed) that is not done.",
        formatter_class=HelpFormatter)
    run.add_argument("--config", default="paper", metavar="paper|FILE|study:NAME[#K]",
                     help="the paper's configuration, a run file (studies/runs/), or the K best trials of a study")
    run.add_argument("--benchmark", help="benchmark (default: the config's, else grid)")
    run.add_argument("--methods", nargs="+", metavar="METHOD", help="sec-ddpg and/or ddpg (default: the config's "
                     "method; for paper both)")
    run.add_argument("--seeds", required=True, help="seeds, e.g. 100-131 or 0,1,5-7")
    run.add_argument("--steps", type=int, help="training steps per cell (default: the config's budget)")
    run.add_argument("--workers", type=int, default=1, help="worker processes")
    run.add_argument("--name", required=True, help="sweep name")
    run.add_argument("--testcases", nargs="+", metavar="NAME", help="test cases (default: every test case)")
    run.add_argument("--root", metavar="DIR", help="directory of the cells' run directories "
                                                   "(default: runs/sweeps/NAME)")
    run.add_argument("--allow-tuning-seeds", action="store_true",
                     help="allow seeds the source study tuned on (study:NAME only; results then overfit)")
    run.add_argument("--no-progress", action="store_true", help="no progress bar")
    run.add_argument("--create-only", action="store_true", help="create the sweep and queue its cells; train "
                                                                 "nothing (workers or `resume` do)")
    run.set_defaults(func=run_run)

    resume = commands.add_parser("resume", help="continue a sweep: killed and failed cells run again",
                                 description="Re-queue killed (stale) cells and failed ones (up to the retry cap) "
                                             "and train what is not done.")
    resume.add_argument("name", help="sweep name")
    resume.add_argument("--workers", type=int, help="worker processes (default: as before)")
    resume.add_argument("--no-progress", action="store_true", help="no progress bar")
    resume.set_defaults(func=run_resume)

    worker = commands.add_parser("worker", help="train cells of an existing sweep in this process (cluster nodes)",
                                 description="Take queued cells of the sweep until none are left; start and stop "
                                             "one on any node at any time (SIGTERM fails the running cell and "
                                             "re-queues it). The storage must be shared, e.g. PostgreSQL.")
    worker.add_argument("name", help="sweep name")
    add_worker_options(worker)
    worker.set_defaults(func=run_worker)

    status = commands.add_parser("status", help="per method: done, running, failed, pending; throughput, ETA")
    status.add_argument("name", help="sweep name")
    status.add_argument("--json", action="store_true", help="one JSON object with a `runs` list")
    status.set_defaults(func=run_status)

    listing = commands.add_parser("list", help="the sweeps in the storage")
    listing.set_defaults(func=run_list)

    for sub in (run, resume):
        add_executor_options(sub)
        sub.add_argument("--engine", choices=POPULATION_ENGINES, help="sb3: one stable-baselines3 agent per cell; "
                         "batched: a worker trains up to --batch-size cells of one configuration and method as one "
                         "batch; population: up to --batch-size cells of any configurations and methods as one "
                         "population (batched and population: ddpg/td3, local executor); the sweep keeps it for "
                         "later calls and workers; None: the sweep's (a new sweep: sb3)")
        sub.add_argument("--batch-size", type=int, metavar="K", help="with --engine batched or population: cells per "
                         "batch at most; None: the sweep's (a new sweep: 8)")
    for sub in (run, resume, worker, status, listing):
        add_storage_option(sub)


def run_run(args: argparse.Namespace) -> int:
    from hpo.sweeps import engine

    workers_device = device(args)
    return run_guarded(lambda: engine.run(source=args.config, benchmark=args.benchmark, methods=args.methods,
                                          seeds=args.seeds, steps=args.steps, workers=args.workers, name=args.name,
                                          test_cases=args.testcases, storage_url=args.storage, root=args.root,
                                          allow_tuning_seeds=args.allow_tuning_seeds, executor=args.executor,
                                          scheduler=args.scheduler, progress=not args.no_progress,
                                          create_only=args.create_only, engine=args.engine,
                                          batch_size=args.batch_size, device=workers_device),
                       args.name, args.storage, kind="sweep", work="cells")


def run_resume(args: argparse.Namespace) -> int:
    from hpo.sweeps import engine

    workers_device = device(args)
    return run_guarded(lambda: engine.resume(args.name, storage_url=args.storage, workers=args.workers,
                                             executor=args.executor, scheduler=args.scheduler,
                                             progress=not args.no_progress, engine=args.engine,
                                             batch_size=args.batch_size, device=workers_device),
                       args.name, args.storage, kind="sweep", work="cells")


def run_worker(args: argparse.Namespace) -> int:
    from hpo.sweeps import engine

    workers_device = device(args)
    return serve(lambda: engine.serve(args.name, storage_url=args.storage, index=args.index, device=workers_device),
                 "sweep", args.name)


def run_status(args: argparse.Namespace) -> int:
    from hpo.sweeps import results
    result = results.status(args.name, storage_url=args.storage)
    print(json.dumps(result.to_json(), indent=2, default=str) if args.json else result.text())
    return 0


def run_list(args: argparse.Namespace) -> int:
    from hpo.sweeps import results
    found = results.list_sweeps(storage_url=args.storage)
    if not found:
        print("no sweeps")
    for s in found:
        counts = {state: sum(c.get(state, 0) for c in s.counts.values())
                  for state in ("done", "running", "failed", "pending")}
        print(f"{s.name}: {s.benchmark}, config {s.source}, {s.steps} steps; "
              + ", ".join(f"{k} {v}" for k, v in counts.items()))
    return 0
