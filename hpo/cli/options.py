"""Option builders shared by the commands, each written once: --storage, --device, the executor
and worker options, and the one place where a command's device is resolved and checked."""
from __future__ import annotations

import argparse
import os

DEVICE_ENV = "SEC_HPO_DEVICE"     # the default --device of the commands that start workers
STORAGE_HELP = ("database URL, e.g. sqlite:///study.db or postgresql://user@host/db (default: the environment "
                "variable SEC_HPO_STORAGE if set, else sqlite:///sec_hpo.db in the working directory)")


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Adds "(default: X)" to an option's help, unless the help already says its default or there
    is none to say (None, False): argparse's own formatter printed "(default: None)" after help
    that had named the default in words."""

    def _get_help_string(self, action: argparse.Action) -> str | None:
        text = action.help or ""
        if "default" in text.lower() or action.default is None or action.default is False:
            return text
        return super()._get_help_string(action)


def add_storage_option(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--storage", metavar="URL", help=STORAGE_HELP)


def add_device_option(parser: argparse.ArgumentParser) -> None:
    """--device of the commands that start workers (resolved by `device`)."""
    parser.add_argument("--device", help=f"torch device the workers train on: cpu, cuda or cuda:N (default: "
                                         f"${DEVICE_ENV}, else cpu); each worker's own choice, not stored with "
                                         "the study or sweep")


def device(args: argparse.Namespace) -> str:
    """The workers' torch device: --device, else $SEC_HPO_DEVICE (a cluster's workers may set it),
    else cpu; checked here, once, before the command writes anything."""
    from hpo.agents.device import check_device  # torch: only for the commands that train
    return check_device(args.device or os.environ.get(DEVICE_ENV) or "cpu")


def add_executor_options(parser: argparse.ArgumentParser) -> None:
    add_device_option(parser)
    parser.add_argument("--executor", choices=("local", "dask"), default="local",
                        help="local: worker processes here; dask: objectives on dask.distributed workers, "
                             "storage and leases kept by this process")
    parser.add_argument("--scheduler", metavar="ADDRESS", help="dask scheduler, e.g. tcp://node1:8786 (default: "
                                                               "a LocalCluster of --workers processes)")


def add_worker_options(parser: argparse.ArgumentParser) -> None:
    add_device_option(parser)
    parser.add_argument("--index", type=int, default=0, help="this worker's number in its trials' records "
                                                             "(e.g. $SLURM_ARRAY_TASK_ID)")
