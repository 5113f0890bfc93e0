"""``python -m nacmosaic.cli``: the same command line as the ``nacmosaic`` script."""

import sys

from nacmosaic.cli import main

sys.exit(main())
