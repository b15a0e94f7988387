"""Throughput benchmark (same as ``shapematch bench``); see shapematch_warp/bench.py."""

import sys

from shapematch_warp.bench import main

if __name__ == "__main__":
    sys.exit(main())
