"""`python -m mjxnav.arena`: see `mjxnav.cli.arena`."""

import sys

from mjxnav.cli.arena import main

if __name__ == "__main__":
    sys.exit(main())
