"""``python -m microcal.cli``: the same as the ``microcal`` command."""

import sys

from microcal.cli import main

sys.exit(main())
