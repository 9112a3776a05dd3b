"""``python -m experiments.multihost``: one process of ``multihost-demo`` (see the package)."""

import sys

from experiments.multihost import main

sys.exit(main())
