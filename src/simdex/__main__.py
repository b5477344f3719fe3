import sys

from simdex.cli import main

sys.exit(main())
