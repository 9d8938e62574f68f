"""`python -m mjxnav.render`: see `mjxnav.cli.render`."""

import sys

from mjxnav.cli.render import main

if __name__ == "__main__":
    sys.exit(main())
