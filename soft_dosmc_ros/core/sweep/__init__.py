"""Monte-Carlo robustness sweeps and gain studies: the pure parts of ``soft-dosmc sweep``.

``spec``: the SPEC grammar (``uniform``, ``normal``, ``loguniform``, ``rel``, ``grid``,
``choice``); ``plan``: varied keys resolved against a scenario document, the draws of every
sample from ``(seed, sample index)`` and the sample's document; ``outcome``: one row of
``samples.csv`` per (sample, controller) and its text form; ``stats``: quantiles, success and
paired win rates, the most influential parameters. The command, its engines (process pool,
Dask) and its files live in :mod:`soft_dosmc_ros.cli.sweep`.
"""
