"""`python -m mjxnav.train`: see `mjxnav.cli.train`."""

import sys

from mjxnav.cli.train import main

if __name__ == "__main__":
    sys.exit(main())
