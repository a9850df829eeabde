"""``python -m jaxseq``: the ``jaxseq`` command."""

from jaxseq.app.cli import main

raise SystemExit(main())
