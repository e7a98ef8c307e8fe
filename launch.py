#!/usr/bin/env python3
"""Run tendril: `python launch.py --sim` or `python launch.py --hardware`; see --help."""

import sys

from tendril.launcher import main

if __name__ == "__main__":
    sys.exit(main())
