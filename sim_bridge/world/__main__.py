"""`python -m sim_bridge.world` (see cli.py)."""

import sys

from sim_bridge.world.cli import main

sys.exit(main())
