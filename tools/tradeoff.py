"""Speed against accuracy (same as ``shapematch tradeoff``); see shapematch_warp/tradeoff.py."""

import sys

from shapematch_warp.tradeoff import main

if __name__ == "__main__":
    sys.exit(main())
