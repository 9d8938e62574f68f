"""`python -m mjxnav.distill`: see `mjxnav.cli.distill`."""

import sys

from mjxnav.cli.distill import main

if __name__ == "__main__":
    sys.exit(main())
