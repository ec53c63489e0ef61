"""``uavmon router``: a Zenoh router in this process, for machines without ``zenohd``.

It opens a Zenoh session in router mode from a JSON5 config (``deploy/zenoh/*.json5``: TLS,
user/password and access control are all honoured, they are Zenoh's own) and serves until
SIGTERM or Ctrl-C.
"""

from __future__ import annotations

import argparse
import json
import signal
import threading

from .config import check_path
from .errors import ConfigError, ServiceError


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", metavar="FILE", help="Zenoh JSON5 router config (default: plain TCP)")
    p.add_argument("--listen", metavar="ENDPOINT", action="append",
                   help="listen endpoint(s), e.g. tcp/0.0.0.0:7447 (override the file's)")
    p.add_argument("--duration", type=float, metavar="S", help="stop after S seconds")


def run(args: argparse.Namespace) -> int:
    import zenoh

    try:
        zc = (zenoh.Config.from_file(str(check_path("--config", args.config))) if args.config
              else zenoh.Config())
        zc.insert_json5("mode", '"router"')
        if args.listen:
            zc.insert_json5("listen/endpoints", json.dumps(args.listen))
        elif not args.config:
            zc.insert_json5("listen/endpoints", '["tcp/127.0.0.1:7447"]')
    except ConfigError:
        raise
    except Exception as e:
        raise ConfigError(f"{args.config or 'router config'}: {str(e).splitlines()[0]}") from e
    try:
        session = zenoh.open(zc)
    except Exception as e:
        raise ServiceError(f"cannot start the Zenoh router: {str(e).splitlines()[0]}") from e
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    print(f"zenoh router {session.info.zid()} running", flush=True)
    stop.wait(args.duration)
    session.close()
    return 0
