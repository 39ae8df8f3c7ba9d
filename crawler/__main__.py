"""`python -m crawler` runs the command line."""

from __future__ import annotations

import sys

from crawler.cli import main

sys.exit(main())
