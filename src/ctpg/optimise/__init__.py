"""Policy optimisation (Algorithm 2): the phases (Adam, BFGS and its line searches), the driver
and :func:`ctpg.optimise.tune.tune`. Pure: no files, no figures; progress and recording are
callbacks. Uses :mod:`ctpg.model` and :mod:`ctpg.solve`.
"""
