"""Run directories (checkpoints, the :class:`ctpg.runs.recorder.RunRecorder` that ``tune`` is given),
the TOML configuration and the registry of built-in systems."""
