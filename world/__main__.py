import sys

from lcv.world.cli import main

sys.exit(main())
