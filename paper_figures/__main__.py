"""`python -m paper_figures`."""

from . import main


raise SystemExit(main())
