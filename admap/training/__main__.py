"""``python -m admap.training``: train or evaluate on synthetic frames (see :mod:`admap.training.cli`)."""
from admap.training.cli import main

raise SystemExit(main())
