"""`python -m benchmark <command>`: the suite's documented entry point, a door to `suite.__main__.main`.

It only hands its argv to the command table of the composition root (`suite/__main__.py`). It is
the one module below `suite/` that imports it: the single exception of tests/test_layout.py.
"""
from __future__ import annotations

import sys

from suite.__main__ import main

if __name__ == "__main__":
    sys.exit(main())
