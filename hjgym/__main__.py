"""``python -m hjgym``: the ``hjgym`` command."""

import sys

from hjgym.cli import main

sys.exit(main())
