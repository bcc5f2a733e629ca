import sys

from metricrl.cli import main

sys.exit(main())
