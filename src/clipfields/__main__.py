import sys

from clipfields.cli import main

sys.exit(main())
