#!/usr/bin/env python3
"""Run tendril: `python launch.py --sim` or `python launch.py --hardware`; see --help."""

import sys

from tendril.zygote import Zygote

if __name__ == "__main__":
    # the zygote imports what the agents import while the launcher imports its own
    zygote = Zygote() if {"--sim", "--hardware"} & set(sys.argv) and \
        not {"-h", "--help"} & set(sys.argv) else None
    from launcher.run import main

    sys.exit(main(zygote=zygote))
