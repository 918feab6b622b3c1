#!/usr/bin/env python
"""``python cli.py ...`` runs the ``dcpi`` command line (``dcpi/cli.py``; installed as the
console script ``dcpi``)."""
import sys

from dcpi.cli import main

if __name__ == "__main__":
    sys.exit(main())
