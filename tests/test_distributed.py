"""Multi-process runs (ctpg.solve.distributed): two local processes train as one does; bad launches are named errors."""

import csv
import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import jax
import pytest

from conftest import xla_flags
from ctpg.cli import jobs as experiment
from ctpg.cli import main as cli
from ctpg.cli.options import launch as from_args
from ctpg.runs import config as cfgmod
from ctpg.solve.distributed import DistributedError, Launch, detected, initialize, parse_address

# 3 scenarios (padded to 4 over two processes), a short horizon and a few iterations of each phase.
SMALL = """
[problem]
theta0 = [-0.5, 0.0, 0.5]
theta_ref = [0.3]
T = 1.0
hidden = 3

[adam]
iterations = 3

[bfgs]
iterations = 2
"""

SRC = str(Path(__file__).resolve().parents[1] / "src")


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def history(path):
    with open(path) as fh:
        return list(csv.DictReader(fh))


def launch_two(args, cwd):
    """``ctpg ARGS`` as processes 0 and 1 of a two-process run (one host device each); their outputs."""
    env = {**os.environ, "XLA_FLAGS": xla_flags(1),
           "PYTHONPATH": os.pathsep.join(filter(None, [SRC, os.environ.get("PYTHONPATH")]))}
    flags = ["--coordinator", f"127.0.0.1:{free_port()}", "--num-processes", "2", "--process-id"]
    procs = [subprocess.Popen([sys.executable, "-m", "ctpg.cli.main", *args, *flags, str(i)], cwd=cwd, env=env, text=True,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE) for i in (0, 1)]
    try:
        outs = [p.communicate(timeout=300) for p in procs]
    finally:
        for p in procs:
            p.kill()
    return [(p.returncode, o, e) for p, (o, e) in zip(procs, outs)]


@pytest.mark.slow
def test_two_processes_train_as_one(small_config, tmp_path):
    (rc0, out0, err0), (rc1, out1, err1) = launch_two(
        ["train", "pendulum", "--config", small_config, "--out", str(tmp_path / "two"), "--no-progress", "--no-figures"], tmp_path)
    assert rc0 == 0 and rc1 == 0, err0[-2000:] + err1[-2000:]
    # process 0 reports; process 1 prints nothing on standard output (gloo's connection lines go to stderr)
    assert "run directory:" in out0 and "final J" in out0
    assert out1 == "" and "final J" not in err1
    assert not err1.count("compiling")

    cfg = cfgmod.load("pendulum", None, small_config)
    experiment.train(cfg, tmp_path / "one", progress=False, figures=False)
    one, two = history(tmp_path / "one" / "history.csv"), history(tmp_path / "two" / "history.csv")
    assert len(one) == len(two) == 1 + 3 + 2
    for a, b in zip(one, two):
        for k in ("iteration", "phase", "n_failed", "evals", "evaluations", "fwd_steps", "bwd_steps"):
            assert a[k] == b[k], (k, a, b)
        for k in ("J", "grad_norm"):
            assert float(b[k]) == pytest.approx(float(a[k]), rel=1e-10), (k, a, b)
    desc = json.loads((tmp_path / "two" / "problem.json").read_text())
    assert desc["n_scenarios"] == 3 and desc["n_devices"] == 2  # split over both processes' devices
    assert json.loads((tmp_path / "two" / "meta.json").read_text())["processes"] == 2
    assert not (tmp_path / "two" / "figures").exists()  # --no-figures


@pytest.mark.parametrize(("flags", "message"), [
    (["--coordinator", "localhost:1234"], "go together; missing --num-processes, --process-id"),
    (["--num-processes", "2", "--process-id", "0"], "missing --coordinator"),
    (["--coordinator", "node001", "--num-processes", "2", "--process-id", "0"], "--coordinator: must be HOST:PORT"),
    (["--coordinator", "node001:0", "--num-processes", "2", "--process-id", "0"], "with a port in 1..65535"),
    (["--coordinator", ":1234", "--num-processes", "2", "--process-id", "0"], "--coordinator: must be HOST:PORT"),
    (["--coordinator", "h:1234", "--num-processes", "0", "--process-id", "0"], "--num-processes: must be an integer >= 1, got 0"),
    (["--coordinator", "h:1234", "--num-processes", "2", "--process-id", "2"], "--process-id: must be in 0..1 (num_processes = 2), got 2"),
    (["--coordinator", "h:1234", "--num-processes", "2", "--process-id", "-1"], "--process-id: must be in 0..1"),
])
def test_bad_launch_options_are_named_errors(flags, message, capsys):
    assert cli.main(["evaluate", "pendulum", *flags]) == 2
    err = capsys.readouterr().err
    assert err.startswith("ctpg evaluate: error: ") and message in err, err


def test_launch_objects_and_addresses():
    assert parse_address("[::1]:8476") == ("[::1]", 8476) and parse_address("node001:65535") == ("node001", 65535)
    with pytest.raises(DistributedError, match=r"Launch.process_id: must be in 0..2 \(num_processes = 3\), got 3"):
        Launch("h:1", 3, 3)
    assert from_args(cli.parser().parse_args(["evaluate", "pendulum"])) is None
    assert from_args(cli.parser().parse_args(["train", "pendulum", "--coordinator", "h:9", "--num-processes", "4",
                                              "--process-id", "3"])) == Launch("h:9", 4, 3)
    assert initialize(Launch("h:9", 1, 0)) is False  # one process: no runtime


def test_initialize_after_jax_started_is_refused():
    jax.devices()  # the backend is up (as after any computation)
    with pytest.raises(DistributedError, match="before any JAX calls"):
        initialize(Launch("127.0.0.1:9", 2, 1))


@pytest.mark.parametrize(("env", "expected"), [
    ({"SLURM_JOB_ID": "7", "SLURM_STEP_NODELIST": "n[1-2]", "SLURM_NTASKS": "2", "SLURM_PROCID": "1", "SLURM_LOCALID": "0"}, "SLURM"),
    ({"SLURM_JOB_ID": "7", "SLURM_STEP_NODELIST": "n1", "SLURM_NTASKS": "1", "SLURM_PROCID": "0", "SLURM_LOCALID": "0"}, None),
    ({"SLURM_JOB_ID": "7", "SLURM_NTASKS": "4"}, None),  # a batch script outside srun
    ({"OMPI_MCA_orte_hnp_uri": "1.0;tcp://10.0.0.1:1", "OMPI_COMM_WORLD_SIZE": "4"}, "Open MPI"),
    ({}, None),
])
def test_cluster_detection(env, expected, monkeypatch):
    for k in list(os.environ):
        if k.startswith(("SLURM_", "OMPI_")):
            monkeypatch.delenv(k)
    for k, v in env.items():
        monkeypatch.setenv(k, v)
    assert detected() == expected
