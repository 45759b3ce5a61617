import sys

from virtual_robot.cli import main

sys.exit(main())
