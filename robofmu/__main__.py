"""``python -m robofmu``: the robofmu command line."""
import sys

from .cli import main

sys.exit(main())
