"""Run-directory files: atomic writes, history round trip, parameter files, checkpoints."""

import json
import sys

import numpy as np
import pytest

from ctpg.optimise.records import Record, TrainState
from ctpg.runs import rundir


def test_history_csv_round_trip_keeps_full_precision(tmp_path):
    recs = [Record(i, "adam", 1.0 / 3 + i, 0.1 * i, i % 2, 0.5 * i, 0.5, 1, 10, 20) for i in range(3)]
    (tmp_path / "h.csv").write_text(rundir.history_csv(recs))
    assert rundir.read_history(tmp_path / "h.csv") == recs


def test_params_files(tmp_path):
    p = np.linspace(-1, 1, 5)
    rundir.save_params(tmp_path, p, 2 * p, [["w", [5], 0, 5]])
    np.testing.assert_array_equal(rundir.load_params(tmp_path), 2 * p)  # a run directory: best
    np.testing.assert_array_equal(rundir.load_params(tmp_path / "params_final.npy"), p)
    np.testing.assert_array_equal(rundir.load_params(tmp_path / "params.json"), 2 * p)
    (tmp_path / "list.json").write_text(json.dumps(p.tolist()))
    np.testing.assert_array_equal(rundir.load_params(tmp_path / "list.json", n=5), p)
    with pytest.raises(ValueError, match="holds 5 parameters, the policy needs 183"):
        rundir.load_params(tmp_path / "list.json", n=183)
    (tmp_path / "nan.json").write_text("[1.0, NaN]")
    with pytest.raises(ValueError, match="non-finite"):
        rundir.load_params(tmp_path / "nan.json")
    with pytest.raises(FileNotFoundError):
        rundir.load_params(tmp_path / "missing.npy")


def test_a_two_dimensional_npy_is_refused(tmp_path):
    np.save(tmp_path / "p.npy", np.ones((2, 3)))
    with pytest.raises(ValueError, match=r"shape \(2, 3\); parameters are one flat vector"):
        rundir.load_params(tmp_path / "p.npy")


@pytest.mark.parametrize(
    "name, content, message",
    [
        ("keys.json", '{"foo": 1}', 'has no "best" entry \\(keys: foo\\)'),
        ("broken.json", "[1.0, 2.", "not valid JSON"),
        ("text.json", '["a", "b"]', r"holds 'a' \(str\) where a number belongs"),
        ("text2.json", '{"best": "abc"}', "holds a str, not a list"),
        ("numeric_strings.json", '["1", "2.5"]', r"holds '1' \(str\) where a number belongs"),
        ("booleans.json", "[true, false, 1.0]", r"holds True \(bool\) where a number belongs"),
        ("nested.json", "[[1, 2], [3, 4]]", "holds a nested list where a number belongs"),
        ("scalar.json", "3.5", "holds a float, not a list"),
        ("bad.npy", "not numpy", "not a readable .npy array"),
        ("p.txt", "1 2 3", "must be a .npy or .json file"),
    ],
)
def test_bad_parameter_files_name_the_file_and_what_was_expected(tmp_path, name, content, message):
    f = tmp_path / name
    f.write_text(content)
    with pytest.raises(ValueError, match=message) as exc:
        rundir.load_params(f)
    assert str(f) in str(exc.value)


def test_checkpoint_round_trip_and_atomic_write(tmp_path):
    st = TrainState(p=np.arange(3.0), iteration=4)
    rundir.save_checkpoint(tmp_path, st)
    back = rundir.load_checkpoint(tmp_path)
    assert back.iteration == 4 and np.array_equal(back.p, st.p)
    assert [f.name for f in tmp_path.iterdir()] == ["checkpoint.pkl"]  # no temporary left behind
    rundir.save_checkpoint(tmp_path, TrainState(p=np.arange(3.0), iteration=5))
    assert sorted(f.name for f in tmp_path.iterdir()) == ["checkpoint.pkl", "checkpoint.prev.pkl"]
    assert rundir.load_checkpoint(tmp_path).iteration == 5
    with pytest.raises(rundir.CheckpointError, match="no usable checkpoint in .*checkpoint.pkl is missing; checkpoint.prev.pkl is missing"):
        rundir.load_checkpoint(tmp_path / "other")


@pytest.mark.parametrize("damage", ["truncate", "flip", "garbage", "empty"])
def test_a_damaged_checkpoint_falls_back_to_the_previous_one(tmp_path, damage):
    for it in (4, 5):
        rundir.save_checkpoint(tmp_path, TrainState(p=np.arange(3.0), iteration=it))
    path = tmp_path / "checkpoint.pkl"
    data = path.read_bytes()
    path.write_bytes({"truncate": data[: len(data) // 2], "flip": data[:-3] + bytes([data[-3] ^ 1]) + data[-2:],
                      "garbage": b"not a checkpoint", "empty": b""}[damage])
    seen = []
    st = rundir.load_checkpoint(tmp_path, warn=seen.append)
    assert st.iteration == 4  # the previous one
    assert len(seen) == 1 and "resuming from checkpoint.prev.pkl (iteration 4)" in seen[0]
    assert ("checksum mismatch" if damage in ("truncate", "flip") else "no header") in seen[0]
    with pytest.warns(UserWarning, match="checkpoint.prev.pkl"):
        rundir.load_checkpoint(tmp_path)
    (tmp_path / "checkpoint.prev.pkl").write_bytes(b"")
    with pytest.raises(rundir.CheckpointError, match="no usable checkpoint .*checkpoint.prev.pkl is not a ctpg checkpoint"):
        rundir.load_checkpoint(tmp_path)


def test_run_lock_refuses_a_live_owner_and_takes_over_a_dead_one(tmp_path):
    import subprocess

    with rundir.RunLock(tmp_path) as lock:
        assert (tmp_path / ".lock").read_text().strip() == str(__import__("os").getpid()) and lock.owned
        with rundir.RunLock(tmp_path) as inner:  # nested in the same process: not taken, not released
            assert not inner.owned
        assert (tmp_path / ".lock").exists()
    assert not (tmp_path / ".lock").exists()
    sleeper = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"])
    try:
        (tmp_path / ".lock").write_text(f"{sleeper.pid}\n")
        with pytest.raises(rundir.RunLockedError, match=f"in use by ctpg process {sleeper.pid}"):
            rundir.RunLock(tmp_path).__enter__()
    finally:
        sleeper.kill()
        sleeper.wait()
    with rundir.RunLock(tmp_path):  # the owner is gone: a stale lock is taken over
        assert (tmp_path / ".lock").exists()


def test_meta_records_versions_and_git():
    m = rundir.meta()
    assert m["packages"]["jax"] and m["packages"]["diffrax"] and "revision" in m["git"]
    if sys.platform == "linux":  # the model name from /proc/cpuinfo, as lscpu shows it
        assert isinstance(m["cpu"], str) and m["cpu"]


def test_a_damaged_checkpoint_is_not_kept_as_the_previous_one(tmp_path):
    """After a fallback, the next save must not replace the good previous checkpoint by the damaged one."""
    for it in (4, 5):
        rundir.save_checkpoint(tmp_path, TrainState(p=np.arange(3.0), iteration=it))
    (tmp_path / "checkpoint.pkl").write_bytes(b"damaged")
    assert rundir.load_checkpoint(tmp_path, warn=lambda s: None).iteration == 4
    rundir.save_checkpoint(tmp_path, TrainState(p=np.arange(3.0), iteration=6))
    (tmp_path / "checkpoint.pkl").write_bytes(b"damaged again")
    assert rundir.load_checkpoint(tmp_path, warn=lambda s: None).iteration == 4  # still the good one


@pytest.mark.slow
def test_a_run_stopped_by_the_flat_layout_resumes_with_the_same_history(tmp_path):
    """tests/data/run_43be9ee: a pendulum run stopped at iteration 2 by revision 43be9ee (its checkpoint pickles
    ctpg.training.TrainState with the stop reasons as text). It resumes here with the history of an uninterrupted run."""
    import shutil
    from pathlib import Path

    from ctpg.cli import main as cli

    old = Path(__file__).parent / "data" / "run_43be9ee"
    run = tmp_path / "old"
    shutil.copytree(old, run)
    assert cli.main(["train", "pendulum", "--resume", "--out", str(run), "--no-progress", "--no-figures"]) == 0
    new = tmp_path / "new"
    assert cli.main(["train", "pendulum", "--config", str(old / "config.toml"), "--out", str(new), "--no-progress", "--no-figures"]) == 0
    rows = lambda d: [(r.iteration, r.phase, r.evaluations) for r in rundir.read_history(d / "history.csv")]
    J = lambda d: np.array([r.J for r in rundir.read_history(d / "history.csv")])
    assert rows(run) == rows(new) and len(rows(new)) == 6
    # The rows before the stop, and the checkpointed parameters the rest starts from, were computed by 43be9ee with
    # XLA's default optimisation; the suite compiles with it off (tests/conftest.py), which rounds differently
    # (observed: 2.8e-13 relative at iteration 0). So the histories agree to rounding here, not to the bit (the
    # bit-for-bit resume within one build is tests/test_faults.py's).
    np.testing.assert_allclose(J(run), J(new), rtol=1e-10, atol=0)


def test_a_run_s_config_toml_is_resolved_with_or_without_the_mark(tmp_path):
    """tests/data/run_43be9ee/config.toml predates the ``[experiment] resolved = true`` mark: beside the run's other
    records it is read as it is (the config its resume uses), and so is one ctpg writes now, which carries the mark."""
    from pathlib import Path

    from ctpg.runs import config as cfgmod

    old = Path(__file__).parent / "data" / "run_43be9ee" / "config.toml"
    data = cfgmod.read_toml(old)
    assert "resolved" not in data["experiment"] and cfgmod.is_resolved(old, data)
    recorded = cfgmod.from_dict(data)
    assert cfgmod.load("pendulum", path=old) == recorded
    (tmp_path / "config.toml").write_text(cfgmod.to_toml(recorded))  # not in a run directory: the mark says it
    assert cfgmod.is_resolved(tmp_path / "config.toml", cfgmod.read_toml(tmp_path / "config.toml"))
    assert cfgmod.load("pendulum", path=tmp_path / "config.toml") == recorded
