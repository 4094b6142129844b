"""``python -m onboard run --drone NAME ...`` (see :mod:`onboard.cli`)."""

import sys

from onboard.cli import main

sys.exit(main())
