"""``python -m nric_cli`` runs the ``nric`` command."""

import sys

from .main import main

sys.exit(main())
