"""The applications on top of the engine: the ``rl-roa`` command line, the benchmark, the demo.

Modules
-------
cli
    ``rl-roa analyze`` and ``rl-roa benchmark`` (the console script).
benchmark
    The paper's Tables II and III (``rl-roa benchmark --suite paper``).
demo
    ``make demo``: a controller certified, then a policy watched while it trains.
inputs
    What a user hands the applications: a controller (a built-in name, ``module:callable``
    or a saved SB3 policy) and recorded transitions (``.npz``).
usage
    User mistakes, caught before any work, and reported in one line.

Unlike the engine (:mod:`rl_roa` and its modules), the applications may import the
benchmark envs (:mod:`rl_roa.envs`), the callbacks (:mod:`rl_roa.callbacks`) and SB3; the
engine never imports them.
"""
