"""Faults and interruptions of `ctpg train`, as a user (or a cluster scheduler) causes them.

A small pendulum run (checkpoint every iteration) is the subject: killed with SIGKILL at
random iterations and resumed, stopped with SIGTERM or SIGINT, resumed with flags that
contradict its recorded config, extended after it finished, and locked by a live process.
Every resumed history is compared bit for bit with the uninterrupted one. The runs finished in
this process draw no figures (``--no-figures``: about 5 s a run here, and none is looked at) but the
one resumed after SIGKILL, so that a resumed run's figures are still drawn end to end once.
"""

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from conftest import trained_run, xla_flags
from ctpg.cli import main as cli
from ctpg.runs import rundir

SMALL = """
[problem]
theta0 = [-0.5, 0.5]
theta_ref = [0.3, 1.0]
T = 1.5
hidden = 3
[solver]
rtol = 1e-6
atol = 1e-9
[adam]
iterations = 60
[bfgs]
iterations = 20
[output]
checkpoint_every = 1
"""


def history(run):
    return [(r.phase, r.J, r.grad_norm, r.n_failed) for r in rundir.read_history(run / "history.csv")]


@pytest.fixture(scope="module")
def reference(tmp_path_factory, small_config):
    return trained_run(tmp_path_factory, ["pendulum", "--config", small_config, "--no-figures"])


def start(out, small_config):
    cmd = [sys.executable, "-m", "ctpg.cli.main", "train", "pendulum", "--config", small_config, "--out", str(out), "--no-progress"]
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "XLA_FLAGS": xla_flags(1)})


def wait_for_iteration(proc, out, k, timeout=120.0):
    """Poll the checkpoint until it holds iteration >= k (the process still running)."""
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        assert proc.poll() is None, f"the run ended before iteration {k}: {proc.communicate()}"
        try:
            if rundir.load_checkpoint(out, warn=lambda s: None).iteration >= k:
                return
        except rundir.CheckpointError:
            pass
        time.sleep(0.005)
    raise AssertionError("no checkpoint in time")


@pytest.mark.slow
def test_sigkill_mid_run_then_resume_is_bit_identical(tmp_path, small_config, reference):
    k = 25  # inside Adam's 60 iterations, with time to spare before the run ends (BFGS resumes: test_training.py)
    out = tmp_path / "killed"
    proc = start(out, small_config)
    wait_for_iteration(proc, out, k)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert proc.returncode == -signal.SIGKILL
    assert (out / ".lock").exists()  # left behind by the killed process: stale, taken over below
    assert cli.main(["train", "pendulum", "--resume", "--out", str(out), "--no-progress"]) == 0
    assert history(out) == history(reference)
    np.testing.assert_array_equal(np.load(out / "params_final.npy"), np.load(reference / "params_final.npy"))
    assert not (out / ".lock").exists()


@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_sigterm_and_sigint_checkpoint_and_exit_130(tmp_path, small_config, reference, sig):
    out = tmp_path / "stopped"
    proc = start(out, small_config)
    wait_for_iteration(proc, out, 5)
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == cli.EXIT_INTERRUPTED, err
    assert f"resume with: ctpg train pendulum --resume --out {out}" in err and "Traceback" not in err
    n = int(err.split("stopped at iteration ")[1].split(";")[0])
    assert len(history(out)) == n + 1 and n >= 4  # every iterate up to the last (index n) was saved
    summary = json.loads((out / "summary.json").read_text())
    assert summary["interrupted"] and not summary["finished"]
    assert cli.main(["train", "pendulum", "--resume", "--out", str(out), "--no-progress", "--no-figures"]) == 0
    assert history(out) == history(reference)


@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")  # the swallowed interrupt, as Python reports it
@pytest.mark.slow
def test_an_interrupt_swallowed_during_compilation_still_stops_the_run(tmp_path, small_config, capsys, monkeypatch):
    """SIGINT that lands in a destructor (as during JAX's compilation) is printed as "Exception ignored"
    by Python and lost; the run must stop at its next iterate anyway (exit 130, a resume line)."""
    from ctpg.solve.ensemble import Ensemble

    class LandsInADestructor:
        def __del__(self):
            # The installed SIGINT handler, called here rather than through os.kill: a delivered signal
            # runs at the next bytecode, which may belong to a gc callback of another library
            # (hypothesis's), where its "Exception ignored" would be reported against another test.
            signal.getsignal(signal.SIGINT)(signal.SIGINT, None)  # raises KeyboardInterrupt here, ignored

    compile_ = Ensemble.compile

    def compile_and_drop(self, *args, **kwargs):
        t = compile_(self, *args, **kwargs)
        LandsInADestructor()
        return t

    monkeypatch.setattr(Ensemble, "compile", compile_and_drop)
    out = tmp_path / "run"
    assert cli.main(["train", "pendulum", "--config", small_config, "--out", str(out), "--no-progress", "--no-figures"]) == 130
    err = capsys.readouterr().err
    assert "stopped at iteration 0; resume with" in err and len(history(out)) == 1


def test_an_interrupt_after_the_checkpoint_outside_the_loop_says_how_to_resume(tmp_path, capsys, monkeypatch, small_config):
    """Ctrl-C that escapes the training loop's own handling (here: as the run writes its files) once a
    checkpoint exists: exit 130 with the resume line, as from inside the loop (the random-moment test below
    met it at 7.2 s on a quiet machine)."""
    from ctpg.cli import jobs

    out = tmp_path / "run"

    def interrupted(cfg, out_dir, **kwargs):
        out_dir.mkdir(parents=True)
        (out_dir / "checkpoint.pkl").write_bytes(b"")
        raise KeyboardInterrupt

    monkeypatch.setattr(jobs, "train", interrupted)
    assert cli.main(["train", "pendulum", "--config", small_config, "--out", str(out), "--no-progress"]) == cli.EXIT_INTERRUPTED
    assert f"ctpg train: interrupted; resume with: ctpg train pendulum --resume --out {out}" in capsys.readouterr().err
    monkeypatch.setattr(jobs, "train", lambda cfg, out_dir, **kwargs: (_ for _ in ()).throw(KeyboardInterrupt))
    assert cli.main(["train", "pendulum", "--config", small_config, "--out", str(tmp_path / "none"), "--no-progress"]) == 130
    assert capsys.readouterr().err.strip() == "ctpg train: interrupted"  # no checkpoint: nothing to resume


@pytest.mark.slow
def test_an_interrupt_at_a_random_moment_stops_the_run(tmp_path, small_config):
    """From the start of the process through imports, compilation and training: never a finished run."""
    rng = np.random.default_rng(7)
    for k, delay in enumerate(rng.uniform(0.5, 8.0, size=5)):
        out = tmp_path / f"run{k}"
        proc = start(out, small_config)
        time.sleep(delay)
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=120)
        # 130 from ctpg; -SIGINT when it lands before ctpg's main() runs (a shell reports that as 130 too)
        assert proc.returncode in (cli.EXIT_INTERRUPTED, -signal.SIGINT), (delay, proc.returncode, err)
        if (out / "checkpoint.pkl").exists():
            assert "resume with: ctpg train pendulum --resume" in err, (delay, err)


@pytest.mark.slow
def test_resume_refuses_contradicting_flags_and_extends_a_finished_run(tmp_path, capsys, small_config, reference):
    out = tmp_path / "short"
    assert cli.main(["train", "pendulum", "--config", small_config, "--bfgs-iters", "8", "--out", str(out), "--no-progress",
                     "--no-figures"]) == 0
    capsys.readouterr()
    for problem, flags, text in (("pendulum", ["--seed", "3"], "--seed 3 (the run has 0)"),
                                 ("pendulum", ["--method", "direct"], "--method direct"),
                                 ("pendulum", ["--config", small_config], "a resumed run keeps its own config.toml"),
                                 ("missile", [], "PROBLEM missile (the run is of pendulum)")):
        assert cli.main(["train", problem, "--resume", "--out", str(out), *flags]) == 2
        err = capsys.readouterr().err
        assert "refused" in err and text in err and "Traceback" not in err
    # the BFGS phase stopped at its cap of 8; 12 more iterations give the uninterrupted run with 20
    assert json.loads((out / "summary.json").read_text())["stop_reasons"] == ["adam: iteration cap", "bfgs: iteration cap"]
    assert cli.main(["train", "pendulum", "--resume", "--bfgs-iters", "20", "--out", str(out), "--no-progress", "--no-figures"]) == 0
    assert history(out) == history(reference)
    assert "iterations = 20" in (out / "config.toml").read_text().split("[bfgs]")[1]
    # a resume that has nothing to run (Adam is over, BFGS at its cap) keeps the record of what ran
    recorded = (out / "config.toml").read_text()
    assert cli.main(["train", "pendulum", "--resume", "--adam-iters", "7", "--out", str(out), "--no-progress", "--no-figures"]) == 0
    assert (out / "config.toml").read_text() == recorded and history(out) == history(reference)
    assert cli.main(["train", "pendulum", "--config", small_config, "--stop-after", "0", "--out", str(tmp_path / "z")]) == 2
    assert "--stop-after must be >= 1" in capsys.readouterr().err


@pytest.mark.slow
def test_resume_with_a_phase_turned_off_does_not_crash(tmp_path, small_config):
    """Stopped inside Adam, resumed with --adam-iters 0: Adam is over, BFGS runs from the last iterate."""
    out = tmp_path / "run"
    assert cli.main(["train", "pendulum", "--config", small_config, "--stop-after", "4", "--out", str(out), "--no-progress",
                     "--no-figures"]) == 0
    assert cli.main(["train", "pendulum", "--resume", "--adam-iters", "0", "--out", str(out), "--no-progress", "--no-figures"]) == 0
    phases = [p for p, *_ in history(out)]
    assert phases[:4] == ["init", "adam", "adam", "adam"] and set(phases[4:]) == {"bfgs"} and len(phases) == 24


def test_a_live_owner_locks_the_run_and_corrupt_checkpoints_are_named(tmp_path, capsys, reference, small_config):
    out = tmp_path / "copy"
    out.mkdir()
    for name in ("config.toml", "problem.json", "checkpoint.pkl"):
        (out / name).write_bytes((reference / name).read_bytes())
    sleeper = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        (out / ".lock").write_text(f"{sleeper.pid}\n")
        assert cli.main(["train", "pendulum", "--resume", "--out", str(out), "--no-progress"]) == 2
        err = capsys.readouterr().err
        assert f"in use by ctpg process {sleeper.pid}" in err and "Traceback" not in err
        fresh = tmp_path / "fresh"  # a new run into a folder another live process is writing
        fresh.mkdir()
        (fresh / ".lock").write_text(f"{sleeper.pid}\n")
        assert cli.main(["train", "pendulum", "--config", small_config, "--out", str(fresh), "--no-progress"]) == 2
        assert f"in use by ctpg process {sleeper.pid}" in capsys.readouterr().err
        assert sorted(p.name for p in fresh.iterdir()) == [".lock"]  # nothing written there
    finally:
        sleeper.kill()
        sleeper.wait()
    (out / "checkpoint.pkl").write_bytes(b"ctpg-checkpoint 1 sha256=00\nxx")
    assert cli.main(["train", "pendulum", "--resume", "--out", str(out), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "no usable checkpoint" in err and "checksum mismatch" in err and "checkpoint.prev.pkl is missing" in err


@pytest.mark.slow
def test_simulate_json_with_failing_scenarios_is_strict_json(capsys, tmp_path):
    """Huge gains make every missile scenario leave the valid region: the JSON still parses, with the
    status named and null where a value does not exist."""
    cfg = tmp_path / "one.toml"
    cfg.write_text("[problem.scenarios]\nh0 = [5000.0]\nV0 = [800.0]\naz_cmd = [50.0]\n")
    assert cli.main(["simulate", "missile", "--config", str(cfg), "--gains", "1e6,1e6,1e6", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    (s,) = out["per_scenario"]
    assert s["failed"] and s["status"] == "left valid region" and s["status_code"] == 1
    assert s["t_end"] is not None and 0 < s["t_end"] < 3.0
    assert cli.main(["simulate", "missile", "--config", str(cfg), "--gains", "1e6,1e6,1e6"]) == 0
    text = capsys.readouterr().out
    assert "status=left valid region" in text and "t_end=" in text


def _leftovers(folder):
    return sorted(str(p) for p in folder.rglob(".*") if ".tmp" in p.name)


def test_file_faults_are_one_line_naming_the_path_and_the_cause(tmp_path, capsys, monkeypatch):
    import errno
    from pathlib import Path

    afile = tmp_path / "afile"
    afile.write_text("not a folder")
    cases = [
        (["train", "pendulum", "--out", str(afile / "run")], f"{afile / 'run'}: a part of the path is a file, not a folder"),
        (["train", "pendulum", "--out", str(afile)], f"{afile}: exists and is a file, not a folder"),
        (["simulate", "pendulum", "--gains", "5,0.5,1", "--csv", str(tmp_path)], f"{tmp_path}: is a folder, not a file"),
        (["validate", "pendulum", "--samples", "2", "--gains", "5,0.5,1", "--out", str(afile / "v")],
         f"{afile / 'v'}: a part of the path is a file, not a folder"),
    ]
    for argv, message in cases:
        assert cli.main(argv) == 2, argv
        err = capsys.readouterr().err
        assert err.strip().endswith(message) and "Traceback" not in err and "Errno" not in err and err.count("\n") == 1, err
    mkdir = Path.mkdir  # a folder the user may not write (as root, chmod does not stop us: the refusal is mocked)

    def refused(self, *a, **k):
        if self.name == "locked":
            raise PermissionError(errno.EACCES, "Permission denied", str(self))
        return mkdir(self, *a, **k)

    monkeypatch.setattr(Path, "mkdir", refused)
    assert cli.main(["train", "pendulum", "--out", str(tmp_path / "locked"), "--no-progress"]) == 2
    assert capsys.readouterr().err.strip().endswith(f"{tmp_path / 'locked'}: permission denied")


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into read-only folders")
def test_a_read_only_out_folder_is_one_line(tmp_path, capsys):
    ro = tmp_path / "ro"
    ro.mkdir(mode=0o555)
    assert cli.main(["train", "pendulum", "--out", str(ro / "run"), "--no-progress"]) == 2
    assert capsys.readouterr().err.strip().endswith(f"{ro / 'run'}: permission denied")


@pytest.mark.slow
def test_a_full_disk_stops_the_run_cleanly_and_the_resume_continues_it(tmp_path, small_config, capsys, monkeypatch, reference):
    """The disk fills at the fourth checkpoint: one line, exit 2, no temporary file left (they kept a
    full disk full); once there is room, the resume gives the uninterrupted history."""
    import errno

    from ctpg.reporting import files

    calls = {"n": 0}
    fsync = os.fsync

    def filling(fd):
        calls["n"] += 1
        if calls["n"] > 12:  # problem.json, meta.json, config.toml and a few checkpoints fit
            raise OSError(errno.ENOSPC, "No space left on device")
        return fsync(fd)

    monkeypatch.setattr(files.os, "fsync", filling)
    out = tmp_path / "run"
    assert cli.main(["train", "pendulum", "--config", small_config, "--out", str(out), "--no-progress", "--no-figures"]) == 2
    err = capsys.readouterr().err
    assert "no space left on the device" in err and "Traceback" not in err, err
    assert _leftovers(tmp_path) == []
    monkeypatch.setattr(files.os, "fsync", fsync)
    assert cli.main(["train", "pendulum", "--resume", "--out", str(out), "--no-progress", "--no-figures"]) == 0
    assert history(out) == history(reference)
