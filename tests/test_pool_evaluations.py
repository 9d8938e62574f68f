"""experiments.pool_evaluations: seeds pooled per variant against a reference, from the
results.json files `mjxnav.evaluate` writes."""

import json

import numpy as np
import pytest

from experiments import pool_evaluations
from mjxnav.evaluation.stats import difference_interval, wilson_interval


def _evaluation(folder, success, collision, trials, seed=777, jitter=0.0, scenario="random"):
    folder.mkdir(parents=True)
    result = {"trials": trials, "success_rate": success / trials,
              "collision_rate": collision / trials,
              "timeout_rate": (trials - success - collision) / trials, "time_to_goal_s": 4.0}
    (folder / "results.json").write_text(json.dumps(
        {"seed": seed, "trials": trials, "jitter_m": jitter, "policy": str(folder),
         "collision_prevention": None, "scenarios": {scenario: result}}))
    return folder


def test_pools_each_variant_and_compares_it_with_the_first(tmp_path, fresh_seed):
    rng = np.random.default_rng(fresh_seed)
    n = int(rng.integers(50, 500))
    ref_s, ref_c = int(rng.integers(0, n // 2)), int(rng.integers(0, n // 4))
    ref = _evaluation(tmp_path / "ref", ref_s, ref_c, n)
    runs = [(int(rng.integers(0, n // 2)), int(rng.integers(0, n // 4))) for _ in range(3)]
    folders = [_evaluation(tmp_path / f"s{i}", s, c, n) for i, (s, c) in enumerate(runs)]
    out = tmp_path / "out"
    assert pool_evaluations.main(["--out", str(out), f"planner={ref}",
                                  "policy=" + ",".join(map(str, folders))]) == 0
    doc = json.loads((out / "pooled.json").read_text())
    assert doc["reference"] == "planner"
    assert doc["layouts"] == {"scenario": "random", "trials": n, "seed": 777, "jitter_m": 0.0}
    policy = doc["variants"]["policy"]
    wins, hits = sum(s for s, _ in runs), sum(c for _, c in runs)
    assert policy["trials"] == 3 * n and policy["success"]["count"] == wins
    assert policy["success"]["ci95"] == pytest.approx(wilson_interval(wins, 3 * n))
    m = policy["minus_reference"]
    assert [m["success"][k] for k in ("difference", "low", "high")] == pytest.approx(
        difference_interval(wins, 3 * n, ref_s, n))
    assert [m["collision"][k] for k in ("difference", "low", "high")] == pytest.approx(
        difference_interval(hits, 3 * n, ref_c, n))
    timeouts = 3 * n - wins - hits
    assert m["timeout"]["difference"] == pytest.approx(timeouts / (3 * n) - (n - ref_s - ref_c) / n)
    per_run = policy["per_run_success_minus_reference"]
    assert [d["difference"] for d in per_run] == pytest.approx([(s - ref_s) / n for s, _ in runs])
    assert "minus_reference" not in doc["variants"]["planner"]
    text = (out / "pooled.md").read_text()
    assert "| policy | 3 |" in text and "(reference)" in text


def test_bad_arguments_get_one_line_and_exit_2(tmp_path, capsys):
    a = _evaluation(tmp_path / "a", 90, 5, 100)
    b = _evaluation(tmp_path / "b", 80, 5, 100, seed=1)
    c = _evaluation(tmp_path / "c", 80, 5, 200)
    out = str(tmp_path / "out")
    cases = [
        ([f"ref={a}", f"x={b}"], "different layouts"),
        ([f"ref={a}", f"x={c}"], "different layouts"),
        ([f"ref={a}", f"x={tmp_path / 'missing'}"], "is not an evaluation"),
        ([f"ref={a}", "x="], "LABEL=FOLDER"),
        ([f"ref={a}"], "at least one variant"),
        ([f"ref={a}", f"x={a}", f"x={a}"], "given twice"),
        (["--scenario", "env1", f"ref={a}", f"x={a}"], "scenario 'env1'"),
    ]
    for argv, message in cases:
        assert pool_evaluations.main(["--out", out, *argv]) == 2
        err = capsys.readouterr().err
        assert message in err and err.count("\n") == 1, (argv, err)
    assert not (tmp_path / "out").exists()
