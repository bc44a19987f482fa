"""``python -m hjgym.cli``: the ``hjgym`` command."""

import sys

from hjgym.cli.main import main

sys.exit(main())
