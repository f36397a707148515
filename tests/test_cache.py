"""The persistent compilation cache (ctpg.solve.cache): where it is, that the CLI switches it on, and that
every command's compiled functions can be written to it (no host callbacks)."""

import logging
import os
import subprocess
import sys
from pathlib import Path

import pytest

from ctpg.cli import main as cli
from ctpg.solve.cache import ENV, default_cache_dir


def test_cache_folder_from_the_environment(tmp_path):
    assert default_cache_dir({ENV: str(tmp_path / "c")}) == tmp_path / "c"
    assert default_cache_dir({ENV: "", "XDG_CACHE_HOME": str(tmp_path)}) is None  # the empty string: off
    assert default_cache_dir({ENV: "  "}) is None
    assert default_cache_dir({"XDG_CACHE_HOME": str(tmp_path)}) == tmp_path / "ctpg"
    assert default_cache_dir({}) == Path.home() / ".cache" / "ctpg"
    assert default_cache_dir({ENV: "~/x"}) == Path.home() / "x"


def test_enable_compilation_cache_off_by_environment(monkeypatch):
    import ctpg

    monkeypatch.setenv(ENV, "")
    assert ctpg.enable_compilation_cache() is None


def _cli_env(**changes):
    """The environment of a fresh ``ctpg`` process as a user has it: none of the suite's cache settings."""
    env = {k: v for k, v in os.environ.items()
           if k not in (ENV, "JAX_COMPILATION_CACHE_DIR", "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "EQX_ON_ERROR")}
    env.update(changes)
    return env


SIMULATE = [sys.executable, "-m", "ctpg.cli", "simulate", "pendulum", "--gains", "5,0.5,1", "--scenario", "theta0=0.5,theta_ref=0"]


@pytest.mark.slow
def test_the_cli_caches_by_default_and_a_second_run_loads_the_simulation(tmp_path):
    """By default (no CTPG_CACHE_DIR) the cache is $XDG_CACHE_HOME/ctpg; the simulation (``jit_run``) is written
    there, the second identical command loads it (JAX's own log line), and prints the same result."""
    env = _cli_env(XDG_CACHE_HOME=str(tmp_path), JAX_LOG_COMPILES="1")
    first = subprocess.run(SIMULATE, capture_output=True, text=True, env=env, timeout=300)
    assert first.returncode == 0, first.stderr
    entries = sorted(p.name.split("-")[0] for p in (tmp_path / "ctpg").iterdir())
    assert "jit_run" in entries
    second = subprocess.run(SIMULATE, capture_output=True, text=True, env=env, timeout=300)
    assert second.returncode == 0, second.stderr
    assert "Persistent compilation cache hit for 'jit_run'" in second.stderr
    assert second.stdout == first.stdout


def test_an_empty_cache_dir_switches_the_cache_off(tmp_path, monkeypatch):
    """``CTPG_CACHE_DIR=""``: the CLI gives JAX no cache folder (also not one the user's JAX_COMPILATION_CACHE_DIR
    named) and makes none; the user's EQX_ON_ERROR is kept."""
    monkeypatch.setenv(ENV, "")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    monkeypatch.setenv("JAX_COMPILATION_CACHE_DIR", str(tmp_path / "jax"))
    monkeypatch.setenv("EQX_ON_ERROR", "raise")
    cli._compilation_cache()
    assert "JAX_COMPILATION_CACHE_DIR" not in os.environ and os.environ["EQX_ON_ERROR"] == "raise"
    assert not (tmp_path / "xdg").exists() and not (tmp_path / "jax").exists()


def test_the_default_cache_is_made_and_given_to_jax(tmp_path, monkeypatch):
    monkeypatch.delenv(ENV, raising=False)
    monkeypatch.delenv("JAX_COMPILATION_CACHE_DIR", raising=False)
    monkeypatch.delenv("EQX_ON_ERROR", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    cli._compilation_cache()
    assert os.environ["JAX_COMPILATION_CACHE_DIR"] == str(tmp_path / "ctpg") and (tmp_path / "ctpg").is_dir()
    assert os.environ["EQX_ON_ERROR"] == "nan"


def test_an_unwritable_cache_folder_is_a_notice_not_a_failure(tmp_path, monkeypatch, capsys):
    """A cache folder that cannot be made leaves the cache off and says so in one line; the command runs."""
    blocker = tmp_path / "file"
    blocker.write_text("")
    monkeypatch.setenv(ENV, str(blocker / "cache"))
    monkeypatch.delenv("JAX_COMPILATION_CACHE_DIR", raising=False)
    cli._compilation_cache()
    assert "JAX_COMPILATION_CACHE_DIR" not in os.environ
    err = capsys.readouterr().err
    assert err.startswith("ctpg: compilation cache off: ") and str(blocker) in err and err.count("\n") == 1


class _CacheLog(logging.Handler):
    """JAX's persistent-cache decisions, by module name: written, loaded, or refused (host callbacks)."""

    def __init__(self):
        super().__init__(logging.DEBUG)
        self.lines = []

    def emit(self, record):
        self.lines.append(record.getMessage())

    def names(self, what):
        return {line.split("'")[1] for line in self.lines if what in line and "'" in line}


# Each command on the small pendulum: its main compiled functions must not carry host callbacks.
COMMANDS = {
    "simulate": ["simulate", "pendulum", "--gains", "4.9,0.5,1"],
    "evaluate": ["evaluate", "pendulum", "--seed", "3"],
    "validate": ["validate", "pendulum", "--gains", "4.9,0.5,1", "--samples", "6", "--no-progress"],
    "falsify": ["falsify", "pendulum", "--gains", "4.9,0.5,1", "--budget", "6", "--no-progress"],
    "train": ["train", "pendulum", "--adam-iters", "1", "--bfgs-iters", "0", "--no-progress"],
}


@pytest.mark.slow
@pytest.mark.parametrize("command", sorted(COMMANDS))
def test_every_command_compiles_without_host_callbacks(command, tmp_path, monkeypatch, capsys):
    """The suite runs with the cache on and ``EQX_ON_ERROR=nan``, as the CLI does (tests/conftest.py). Every
    function a command compiles is cacheable: JAX refuses none of them for host callbacks, and the
    command's functions reach the cache (written, or loaded where another test wrote them first)."""
    import jax

    monkeypatch.chdir(tmp_path)
    log = _CacheLog()
    loggers = [logging.getLogger(n) for n in ("jax._src.compiler", "jax._src.compilation_cache")]
    old = [(lg, lg.level) for lg in loggers]
    for lg in loggers:
        lg.addHandler(log)
        lg.setLevel(logging.DEBUG)
    argv = list(COMMANDS[command])
    if command in ("validate", "falsify", "train"):
        argv += ["--out", str(tmp_path / "out")]
    try:
        with jax.log_compiles(False):
            assert cli.main(argv) == 0
    finally:
        for lg, level in old:
            lg.removeHandler(log)
            lg.setLevel(level)
    capsys.readouterr()
    assert log.names("because it uses host callbacks") == set()
    assert log.names("Writing") | log.names("cache hit for") != set(), log.lines[-5:]
