"""`python -m nscbf` is the `nscbf` command."""

import sys

from nscbf.cli import main

sys.exit(main())
