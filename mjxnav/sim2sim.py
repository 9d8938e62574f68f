"""`python -m mjxnav.sim2sim`: see `mjxnav.cli.sim2sim`."""

import sys

from mjxnav.cli.sim2sim import main

if __name__ == "__main__":
    sys.exit(main())
