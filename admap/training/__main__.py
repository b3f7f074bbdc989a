"""``python -m admap.training``: train or evaluate on synthetic frames (see :mod:`admap.training.train`)."""
from admap.training.train import main

raise SystemExit(main())
