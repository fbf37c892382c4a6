"""``python -m facemorph.cli``: the ``facemorph`` command."""

import sys

from . import main

sys.exit(main())
