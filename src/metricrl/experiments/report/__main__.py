"""python -m metricrl.experiments.report ... (the same as `metricrl report ...`)."""

import sys

from metricrl.experiments.report.cli import main_report

sys.exit(main_report(sys.argv[1:]))
