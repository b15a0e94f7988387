"""``python -m shapematch_warp``: the ``shapematch`` command."""

import sys

from .cli import main

sys.exit(main())
