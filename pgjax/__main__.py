"""``python -m pgjax``: the ``pgjax`` command line (:mod:`pgjax.cli`)."""

import sys

from pgjax.cli import main

sys.exit(main())
