"""``python -m lcv``: the same as the ``lcv`` command."""

import sys

from lcv.deploy.cli import main

sys.exit(main())
