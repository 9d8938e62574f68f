"""`python -m mjxnav.evaluate`: see `mjxnav.cli.evaluate`."""

import sys

from mjxnav.cli.evaluate import main

if __name__ == "__main__":
    sys.exit(main())
