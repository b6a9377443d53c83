"""``python -m tetraloc``: the command line (``tetraloc --help``)."""

from tetraloc.pipelines.cli import main

raise SystemExit(main())
