"""`python -m chorus` runs the `chorus` command."""

import sys

from chorus.cli import main

sys.exit(main())
