"""The graph's Zenoh router: every node is a client of it. Started first by the launcher."""
from __future__ import annotations

import argparse
import json
import signal
import sys
import threading

from locus_runtime.bus import Bus
from locus_runtime.node import die_with_parent


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--endpoint", required=True, help="tcp/<host>:<port> to listen on")
    ap.add_argument("--config", default=None, help="router JSON5 (default configs/zenoh/router.json5)")
    args = ap.parse_args(argv)
    die_with_parent()
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    bus = Bus("router", args.endpoint, mode="router", config_file=args.config)
    try:
        print(json.dumps({"node": "router", "level": "info", "event": "ready", "endpoint": args.endpoint}),
              file=sys.stderr, flush=True)
        while not stop.wait(0.2):
            pass
    finally:
        bus.close()
        print(json.dumps({"node": "router", "level": "info", "event": "shutdown", "session_closed": bus.closed}),
              file=sys.stderr, flush=True)


if __name__ == "__main__":
    main()
