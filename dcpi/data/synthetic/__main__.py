"""``python -m dcpi.data.synthetic``: see :func:`dcpi.data.synthetic.cli.main`."""
import sys

from dcpi.data.synthetic.cli import main

if __name__ == "__main__":
    sys.exit(main())
