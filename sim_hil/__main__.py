"""``python -m sim_hil run ...``: the HIL emulator (see :mod:`sim_hil.emulator`)."""

import sys

from sim_hil.emulator import main

sys.exit(main())
