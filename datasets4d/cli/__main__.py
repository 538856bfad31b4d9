"""`python -m datasets4d.cli`: the d4d command line."""

import sys

from datasets4d.cli.main import main

sys.exit(main())
