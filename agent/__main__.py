import sys

from lcv.agent.cli import main

sys.exit(main())
