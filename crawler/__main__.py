"""`python -m crawler` runs the command line."""

from __future__ import annotations

import sys

from crawler.cli import run

sys.exit(run())
