"""``python -m tandem``: the ``tandem`` command."""

import sys

from tandem.cli.launch import main

sys.exit(main())
