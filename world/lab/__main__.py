import sys

from lcv.world.lab.cli import main

sys.exit(main())
