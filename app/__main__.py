"""``python -m reflectlab.app``: the workstation."""
from .main import main

raise SystemExit(main())
