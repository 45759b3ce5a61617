import sys

from elastic_hil.cli import main

sys.exit(main())
