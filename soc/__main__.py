"""``python -m soc CONFIG``: the Smart Operation Center (what ``safetaxi soc --config CONFIG`` runs).

Exit status: 0 after SIGINT / SIGTERM; 2 for a bad configuration or accounts
file (one line naming the file, the key and the problem); 1 when it cannot
start otherwise (e.g. a port in use).
"""
from safetaxi.threads import limit_blas_threads

limit_blas_threads()  # before anything imports numpy

import logging  # noqa: E402
import sys  # noqa: E402


def main(argv: list[str]) -> int:
    if len(argv) != 1:
        print("usage: python -m soc CONFIG", file=sys.stderr)
        return 2
    logging.basicConfig(level=logging.INFO)
    from soc.app import run_soc

    return run_soc(argv[0])


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
