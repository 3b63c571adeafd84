"""``python -m clipfields.eval.queries``: the query table's command line
(:func:`clipfields.eval.queries.main`)."""

import sys

from clipfields.eval.queries._cli import main

if __name__ == "__main__":
    sys.exit(main())
