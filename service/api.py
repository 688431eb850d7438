"""``mslnet api`` (``python -m service.api``): the HTTP API alone, under uvicorn, against
``MSLNET_BROKER_URL``: what the container image runs, and the API half of a deployment whose
workers run elsewhere (``mslnet worker``).

Settings are read before uvicorn starts, so a value that cannot be taken is one line naming the
variable and exit 2, as ``mslnet serve`` and ``mslnet worker`` answer it: uvicorn's own
``--factory`` loading printed a 40-line traceback for it and exited 1.
"""

from __future__ import annotations

import argparse
import sys

from service.commands import cannot_listen, within


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--host", default="127.0.0.1", help="address to listen on (default 127.0.0.1)"
    )
    parser.add_argument(
        "--port",
        type=within(1, 65535, "a TCP port"),
        default=8000,
        help="port to listen on (default 8000)",
    )
    parser.add_argument(
        "--proxy-headers",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="take the client's address and scheme from X-Forwarded-For and X-Forwarded-Proto "
        "sent by the proxies FORWARDED_ALLOW_IPS names (default on, 127.0.0.1 only; uvicorn's)",
    )
    parser.add_argument(
        "--log-level",
        choices=("critical", "error", "warning", "info", "debug"),
        default="info",
        help="uvicorn's log level (default info)",
    )


def run_api(args: argparse.Namespace) -> int:
    from worker.settings import SettingsError, get_settings

    try:
        settings = get_settings()
        settings.require_broker()  # without one every upload is refused 503: say it now
    except (RuntimeError, SettingsError) as exc:
        print(f"mslnet api: {exc}", flush=True)
        return 2
    if why := cannot_listen(args.host, args.port):
        print(f"mslnet api: {why}", flush=True)
        return 2
    import uvicorn

    from service.app import create_app
    from service.framing import HTTP_PROTOCOL

    try:
        app = create_app(settings)
    except RuntimeError as exc:  # storage the settings name that cannot be (open_storage)
        print(f"mslnet api: {exc}", flush=True)
        return 2
    uvicorn.run(
        app,
        host=args.host,
        port=args.port,
        proxy_headers=args.proxy_headers,
        log_level=args.log_level,
        http=HTTP_PROTOCOL,
    )
    return 0


def register(subparsers) -> None:
    parser = subparsers.add_parser(
        "api",
        help="run the HTTP job API alone (workers elsewhere, on MSLNET_BROKER_URL)",
        description="Run the HTTP job API under uvicorn. It queues jobs on MSLNET_BROKER_URL for "
        "`mslnet worker` processes, sharing MSLNET_DATA_DIR (or MSLNET_STORAGE_URL) with them. "
        "A setting that cannot be taken stops it before it listens, one line, exit 2.",
    )
    add_arguments(parser)
    parser.set_defaults(func=run_api)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="mslnet api")
    add_arguments(parser)
    return run_api(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
