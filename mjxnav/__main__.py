"""`python -m mjxnav` is `python -m mjxnav.train`."""

import sys

from mjxnav.cli.train import main

sys.exit(main())
