"""Plants and example problems: linear (LQR), the pendulum, wing rock and the paper's missile.

Each built-in is a package (``pendulum/``, ``wing_rock/``, ``missile/``) whose ``SYSTEM`` is its
:class:`ctpg.System`, with its cases (and optimiser schedules) as TOML files in its ``configs/``
folder; :mod:`ctpg.runs.registry` knows them by their command-line names.
"""
