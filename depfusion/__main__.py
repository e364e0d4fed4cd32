"""``python -m depfusion``: the command line (``depfusion --help``)."""

import sys

from depfusion.service.cli import main

sys.exit(main())
