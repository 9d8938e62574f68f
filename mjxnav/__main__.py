"""`python -m mjxnav` is `python -m mjxnav.train`."""

import sys

from mjxnav.train import main

sys.exit(main())
