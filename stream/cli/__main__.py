"""``python -m stream.cli``: the `choreograph` command."""

import sys

from .main import main

sys.exit(main())
