"""Rest stability of contacts (same as ``shapematch rest``); see shapematch_warp/rest.py."""

import sys

from shapematch_warp.rest import main

if __name__ == "__main__":
    sys.exit(main())
