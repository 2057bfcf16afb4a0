"""`python -m services.cli`: the same as the `slr` command."""

import sys

from services.cli import main

sys.exit(main())
