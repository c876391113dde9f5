"""``python -m companion --config FILE``: the companion program.

Exit status: 0 after SIGTERM / SIGINT (safe command sent, log closed);
2 for a bad configuration (one line on stderr naming file, key and problem);
1 when start-up fails otherwise (a device or port that cannot be opened), so
a supervisor (systemd ``Restart=on-failure``) retries.
"""
from __future__ import annotations

from safetaxi.threads import limit_blas_threads

limit_blas_threads()  # before anything imports numpy

import argparse  # noqa: E402
import asyncio  # noqa: E402
import logging  # noqa: E402
import sys  # noqa: E402
from typing import Sequence  # noqa: E402


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m companion",
                                     description="SAFE-TAXI companion program (one per aircraft)")
    parser.add_argument("--config", required=True, help="TOML configuration file")
    parser.add_argument("--check", action="store_true", help="validate the configuration and exit")
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # argparse already printed its one-line usage error
        return int(exc.code or 0) if exc.code not in (None, 0) else 0

    from .config import FormatError, load_config

    try:
        cfg = load_config(args.config)
    except FormatError as exc:
        print(f"companion: config error: {exc}", file=sys.stderr)
        return 2
    if args.check:
        print(f"companion: {args.config}: OK (aircraft {cfg.aircraft.id}, system {cfg.aircraft.system_id})")
        return 0
    logging.basicConfig(level=getattr(logging, cfg.log.level.upper()), stream=sys.stderr,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    from .runtime import run_companion

    try:
        return asyncio.run(run_companion(cfg))
    except KeyboardInterrupt:
        return 0
    except Exception as exc:
        logging.getLogger("companion").debug("start-up failed", exc_info=True)
        print(f"companion: start-up failed: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
