"""``python -m reflectlab.core.cli`` runs the ``reflectlab`` command."""
import sys

from . import main

sys.exit(main())
