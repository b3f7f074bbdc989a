"""``python -m admap.data.synthetic``: write synthetic frames (see :mod:`admap.data.synthetic.cli`)."""
from admap.data.synthetic.cli import main

raise SystemExit(main())
