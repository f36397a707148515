"""Run-directory files: atomic writes, history round trip, parameter files, checkpoints."""

import json

import numpy as np
import pytest

from ctpg import rundir
from ctpg.training import Record, TrainState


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


def test_checkpoint_round_trip_and_atomic_write(tmp_path):
    st = TrainState(p=np.arange(3.0), iteration=4)
    rundir.save_checkpoint(tmp_path, st)
    back = rundir.load_checkpoint(tmp_path)
    assert back.iteration == 4 and np.array_equal(back.p, st.p)
    assert [f.name for f in tmp_path.iterdir()] == ["checkpoint.pkl"]  # no temporary left behind
    with pytest.raises(FileNotFoundError, match="no checkpoint"):
        rundir.load_checkpoint(tmp_path / "other")


def test_meta_records_versions_and_git():
    m = rundir.meta()
    assert m["packages"]["jax"] and m["packages"]["diffrax"] and "revision" in m["git"]
