"""An exported model scored over a dataset: one process, a Ray actor pool, or shards merged.

This layer sits beside :mod:`admap.training` and :mod:`admap.benchmarks`, above
:mod:`admap.deploy`: it opens model directories and runtime backends, reads frames through
:mod:`admap.data` and scores with :mod:`admap.eval`, which stays a metrics library without
runtimes. ``python -m admap.evaluate`` is its command line.
"""
