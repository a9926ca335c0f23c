"""The ``connav proxy`` commands: CurveZMQ keys and serving a teacher's history to students."""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path
from typing import Annotated

import typer

from connav.cli.common import _fail
from connav.errors import ConnavError

proxy_app = typer.Typer(
    no_args_is_help=True, help="Serve a teacher's history to students over the network."
)


@proxy_app.command("keygen")
def proxy_keygen(
    folder: Annotated[Path, typer.Argument(help="Folder for the key files.")],
    name: Annotated[str, typer.Option(help="The key's name: NAME.key and NAME.key_secret.")],
) -> None:
    """Write a CurveZMQ keypair: NAME.key (public, to hand out) and NAME.key_secret (keep)."""
    from connav.transfer.network import keygen

    try:
        public, secret = keygen(folder, name)
    except (ConnavError, OSError) as exc:
        _fail(exc)
    typer.echo(json.dumps({"public": str(public), "secret": str(secret)}))


@proxy_app.command("serve")
def proxy_serve(
    history: Annotated[Path, typer.Option(help="The teacher's history folder.")],
    bind: Annotated[
        str, typer.Option(help="tcp://HOST:PORT to listen on (port 0: a free one).")
    ] = "tcp://127.0.0.1:5555",
    key: Annotated[
        Path | None, typer.Option(help="CurveZMQ: this teacher's NAME.key_secret.")
    ] = None,
    allow: Annotated[
        Path | None, typer.Option(help="CurveZMQ: folder of the students' allowed NAME.key files.")
    ] = None,
    deadline_s: Annotated[
        float, typer.Option(help="An answer computed later than this (seconds) is an error reply.")
    ] = 2.0,
    workers: Annotated[
        int, typer.Option(help="Threads computing answers (students are served round-robin).")
    ] = 2,
    queue: Annotated[
        int, typer.Option(help="Requests waiting for a worker; one more gets a 'busy' error reply.")
    ] = 64,
    batch: Annotated[
        int,
        typer.Option(
            help="Waiting requests one worker answers together (object-map queries share one pass)."
        ),
    ] = 8,
) -> None:
    """Answer students' object-map and localize queries on a history (its learned localiser
    trains on the first start, then is reused from HISTORY/.connav) with --workers threads.
    Prints the bound endpoint as JSON on stdout, one JSON log line per request on stderr;
    SIGTERM or Ctrl-C stops it."""
    import logging
    import signal

    from connav.data.history import load_history
    from connav.perception.backbones import DEFAULT_BACKBONE, make_backbone
    from connav.perception.cellhead import CellMatcher
    from connav.transfer.localizers import learned_localizer
    from connav.transfer.network import (
        LOG,
        ProxyServer,
        ServerKeys,
        check_pool_options,
        parse_endpoint,
    )
    from connav.transfer.proxy import StudentProxy

    try:
        parse_endpoint(bind, "--bind", bind=True)
        if not (math.isfinite(deadline_s) and deadline_s > 0):
            raise ConnavError(f"--deadline-s must be > 0, got {deadline_s}")
        check_pool_options(workers, queue, batch=batch)
        if (key is None) != (allow is None):
            raise ConnavError("give both --key and --allow, or neither")
        keys = ServerKeys.load(key, allow) if key is not None and allow is not None else None
        if not history.is_dir():
            raise ConnavError(f"history folder not found: {history}")
        h = load_history(history)
        handler = logging.StreamHandler(sys.stderr)
        handler.setFormatter(logging.Formatter("%(message)s"))
        LOG.addHandler(handler)
        LOG.setLevel(logging.INFO)
        LOG.propagate = False
        # The first start trains the place classifier (then cached in HISTORY/.connav).
        LOG.info(json.dumps({"event": "loading", "history": str(history), "views": len(h)}))
        proxy = StudentProxy(h, CellMatcher(make_backbone(DEFAULT_BACKBONE)))
        proxy.localizer = learned_localizer(h)  # as `connav history localizer`
        server = ProxyServer(
            proxy, bind, keys, deadline_s, workers=workers, queue_size=queue, batch=batch
        )
    except (ConnavError, OSError) as exc:
        _fail(exc)

    def stop(_signum: int, _frame: object) -> None:
        server.stop_event.set()  # the loop sees it within 0.1 s, winds down, closes everything

    signal.signal(signal.SIGTERM, stop)
    signal.signal(signal.SIGINT, stop)

    def announce(endpoint: str) -> None:
        # The endpoint once bound (a port 0 bind picks a free one), for scripts to read.
        typer.echo(json.dumps({"endpoint": endpoint, "history": str(history)}))
        sys.stdout.flush()

    try:
        server.serve(announce)
    except (ConnavError, OSError) as exc:
        _fail(exc)
