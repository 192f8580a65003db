"""``python -m amrbridge`` is the ``amrbridge`` command."""

from amrbridge.cli import main

raise SystemExit(main())
