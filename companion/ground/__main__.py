"""``python -m companion.ground`` = ``ground``."""

import sys

from companion.ground.cli import main

sys.exit(main())
