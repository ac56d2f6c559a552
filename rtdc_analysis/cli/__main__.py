import sys

from rtdc_analysis.cli import main

sys.exit(main())
