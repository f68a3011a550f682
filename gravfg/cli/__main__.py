"""``python -m gravfg.cli``: the ``gravfg`` command."""

import sys

from gravfg.cli import main

sys.exit(main())
