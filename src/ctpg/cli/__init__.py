"""The command-line tool ``ctpg`` (:func:`ctpg.cli.main.main`): argument parsing, error mapping, the jobs
(:mod:`ctpg.cli.jobs`) and the benchmark (:mod:`ctpg.cli.bench`)."""
