"""``python -m bayesense``: the same command line as ``bayesense``."""

import sys

from .cli import main

sys.exit(main())
