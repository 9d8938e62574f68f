"""`python -m mjxnav.sweep`: see `mjxnav.cli.sweep`."""

import sys

from mjxnav.cli.sweep import main

if __name__ == "__main__":
    sys.exit(main())
