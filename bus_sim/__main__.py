import sys

from bus_sim.cli import main

sys.exit(main())
