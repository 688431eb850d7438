"""``mslnet worker [--concurrency N]``: run a detection worker against ``MSLNET_BROKER_URL``."""

from __future__ import annotations

import argparse


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--concurrency",
        "-c",
        type=int,
        default=None,
        help="jobs run at once (processes); default MSLNET_WORKER_CONCURRENCY (1)",
    )
    parser.add_argument("--loglevel", default="INFO", help="DEBUG, INFO, WARNING or ERROR")


def run(args: argparse.Namespace) -> int:
    from worker.process import run_worker
    from worker.settings import SettingsError, get_settings
    from worker.warmup import model_refusal

    try:
        settings = get_settings()
        settings.require_broker()
    except (RuntimeError, SettingsError) as exc:
        print(f"mslnet worker: {exc}")
        return 2
    if why := model_refusal(settings.model_path, settings.device):  # every job would fail
        print(f"mslnet worker: {why}")
        return 2
    return run_worker(settings, args.concurrency, args.loglevel)


def register(subparsers) -> None:
    parser = subparsers.add_parser(
        "worker",
        help="run a detection worker (Celery) on MSLNET_BROKER_URL",
        description="Run a detection worker. It takes jobs from MSLNET_BROKER_URL and reads and "
        "writes their files under MSLNET_DATA_DIR, which every worker and the API share.",
    )
    add_arguments(parser)
    parser.set_defaults(func=run)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="mslnet worker")
    add_arguments(parser)
    return run(parser.parse_args(argv))
