"""``python -m starship_mj`` runs the command-line interface."""

import sys

from starship_mj.cli import main

sys.exit(main())
