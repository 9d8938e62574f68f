"""mjxnav.learn.checkpoint on its own: atomic writes, the JSON cleaner, run folders, unreadable files.
(Resume, the saved policy and damaged checkpoints in a real run: test_train and test_reliability.)"""

import json
import math

import numpy as np
import pytest

from mjxnav.learn import checkpoint as ckpt


def test_checkpoint_write_is_atomic(tmp_path, monkeypatch):
    path = tmp_path / "x.bin"
    ckpt.atomic_write(path, b"good")

    def fail(*_):
        raise OSError("disk full")

    monkeypatch.setattr(ckpt.os, "replace", fail)
    with pytest.raises(OSError):
        ckpt.atomic_write(path, b"partial")
    assert path.read_bytes() == b"good"
    assert [p.name for p in tmp_path.iterdir()] == ["x.bin"]


def test_missing_or_corrupt_checkpoint(tmp_path):
    with pytest.raises(ckpt.CheckpointError, match="policy not found"):
        ckpt.load_policy(tmp_path / "nothing")
    bad = tmp_path / "ckpt_000000001.npz"
    bad.write_bytes(b"not a zip")
    with pytest.raises(ckpt.CheckpointError, match="cannot read"):
        ckpt.read_checkpoint_meta(bad)


def test_jsonable_cleans_numpy_and_non_finite(fresh_seed):
    rng = np.random.default_rng(fresh_seed)
    values = rng.normal(size=4).astype(np.float32)
    doc = {"a": values, 1: (np.int64(3), np.bool_(True)), "bad": [math.nan, np.float32("inf")],
           "nested": {"x": np.float64(values[0])}}
    clean = ckpt.jsonable(doc)
    text = json.dumps(clean, allow_nan=False)  # strict JSON: no NaN or inf left
    back = json.loads(text)
    np.testing.assert_allclose(back["a"], values, rtol=1e-6)
    assert back["1"] == [3, True] and back["bad"] == [None, None]
    assert isinstance(clean["1"][1], bool) and back["nested"]["x"] == pytest.approx(float(values[0]))


def test_claimed_run_folders_are_distinct(tmp_path):
    first = ckpt.claim_run_dir("demo-s0", tmp_path)
    second = ckpt.claim_run_dir("demo-s0", tmp_path)
    assert first.is_dir() and second.is_dir() and first != second
    assert first.parent == tmp_path and first.name.startswith("demo-s0-")
    assert ckpt.run_dir_name("demo-s0", tmp_path).name[:len("demo-s0-")] == "demo-s0-"
