"""`python -m mjxnav.export`: see `mjxnav.cli.export`."""

import sys

from mjxnav.cli.export import main

if __name__ == "__main__":
    sys.exit(main())
