"""``python -m regctl.cli``."""

import sys

from . import main

sys.exit(main())
