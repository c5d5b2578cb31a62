import sys

from world.lab.cli import main

sys.exit(main())
