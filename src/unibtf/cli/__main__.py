"""``python -m unibtf.cli``: the same as the ``unibtf`` script (used under torchrun)."""

import sys

from . import main

sys.exit(main())
