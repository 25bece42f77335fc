"""`python -m diffmesh`: the `diffmesh` command; with no arguments, `diffmesh run` (the
built-in default job: ODT on the unit square, 2,000 vertices)."""

from __future__ import annotations

import sys

from ._cli import console_main


if __name__ == "__main__":
    argv = sys.argv[1:]
    console_main(argv if argv else ["run"])
