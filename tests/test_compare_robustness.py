"""experiments.compare_robustness and the difference interval it reports."""

import json

import numpy as np
import pytest

from experiments import compare_robustness
from mjxnav.evaluation.stats import difference_interval, wilson_interval


@pytest.mark.parametrize("k1,n1,k2,n2,expected", [
    # Newcombe (1998), Table II, method 10, examples (a)-(d).
    (56, 70, 48, 80, (0.0524, 0.3339)),
    (9, 10, 3, 10, (0.1705, 0.8090)),
    (6, 7, 2, 7, (0.0582, 0.8062)),
    (5, 56, 0, 29, (-0.0381, 0.1926)),
])
def test_difference_interval_matches_newcombe(k1, n1, k2, n2, expected):
    d, lo, hi = difference_interval(k1, n1, k2, n2)
    assert d == pytest.approx(k1 / n1 - k2 / n2)
    assert (lo, hi) == pytest.approx(expected, abs=1e-4)


def test_difference_interval_is_antisymmetric_and_covers_the_wilson_bounds(fresh_seed):
    rng = np.random.default_rng(fresh_seed)
    for _ in range(20):
        n1, n2 = rng.integers(1, 2000, 2)
        k1, k2 = rng.integers(0, n1 + 1), rng.integers(0, n2 + 1)
        d, lo, hi = difference_interval(k1, n1, k2, n2)
        d2, lo2, hi2 = difference_interval(k2, n2, k1, n1)
        assert (d2, lo2, hi2) == pytest.approx((-d, -hi, -lo))
        assert lo <= d <= hi and -1 <= lo and hi <= 1
        # never wider than the difference of the two Wilson intervals' opposite ends
        (l1, u1), (l2, u2) = wilson_interval(k1, n1), wilson_interval(k2, n2)
        assert lo >= l1 - u2 - 1e-12 and hi <= u1 - l2 + 1e-12
    with pytest.raises(ValueError, match="need trials"):
        difference_interval(1, 0, 1, 2)


def _summary(successes, trials, collisions=0):
    return {"trials": trials, "success_rate": successes / trials,
            "collision_rate": collisions / trials,
            "timeout_rate": (trials - successes - collisions) / trials}


def _sweep(folder, points, trials=100, seed=0, scenario="random"):
    """A robustness folder whose points {label: successes} all have `trials` trials."""
    folder.mkdir(parents=True)
    sweep = {}
    for label in points:
        if "=" in label:
            name, value = label.split("=")
            sweep.setdefault(name, []).append(float(value))
    doc = {"scenario": scenario, "trials_per_point": trials, "seed": seed, "policy": str(folder),
           "command": "python -m experiments.robustness ...", "sweep": sweep,
           "units": {"mass": "relative", "gust": "m/s"},
           "summaries": {label: _summary(k, trials) for label, k in points.items()}}
    (folder / "results.json").write_text(json.dumps(doc))
    return folder


def test_compares_the_common_points_against_the_first(tmp_path):
    a = _sweep(tmp_path / "a", {"nominal": 84, "moderate": 79, "mass=0.1": 80, "gust=1": 70,
                                "lidar_noise=0.05": 82})
    b = _sweep(tmp_path / "b", {"nominal": 80, "moderate": 78, "mass=0.1": 81, "lidar_noise=0.05": 77})
    out = tmp_path / "out"
    assert compare_robustness.main(["--out", str(out), f"nom={a}", f"dr={b}"]) == 0
    doc = json.loads((out / "comparison.json").read_text())
    # the points both have, in the order of experiments.robustness.SWEEP (lidar before mass)
    assert [r["point"] for r in doc["points"]] == ["nominal", "moderate", "lidar_noise=0.05", "mass=0.1"]
    dr = doc["points"][1]["policies"]["dr"]  # moderate
    assert dr["successes"] == 78 and dr["success_ci95"] == pytest.approx(wilson_interval(78, 100))
    assert dr["minus_reference"]["difference"] == pytest.approx(-0.01)
    assert dr["minus_reference"]["ci95"] == pytest.approx(difference_interval(78, 100, 79, 100)[1:])
    assert "minus_reference" not in doc["points"][1]["policies"]["nom"]
    drop = doc["moderate_drop"]["nom"]
    assert drop["drop"] == pytest.approx(0.05)
    assert drop["ci95"] == pytest.approx(difference_interval(84, 100, 79, 100)[1:])
    text = (out / "comparison.md").read_text()
    assert "| nom |" in text and "-1.0 [" in text and "mass=0.1 (relative)" in text
    assert (out / "comparison.png").stat().st_size > 0


def test_refuses_sweeps_it_cannot_compare(tmp_path, capsys):
    a = _sweep(tmp_path / "a", {"nominal": 84, "moderate": 79})
    b = _sweep(tmp_path / "b", {"nominal": 80, "moderate": 78}, trials=200)
    (tmp_path / "empty").mkdir()
    out = str(tmp_path / "out")
    cases = [([f"x={a}", f"y={b}"], "different held-out layouts"),
             ([f"x={a}", f"y={tmp_path / 'empty'}"], "is not a robustness sweep"),
             ([f"x={a}", str(b)], "LABEL=FOLDER"),
             ([f"x={a}", f"x={a}"], "labels must differ"),
             ([f"x={a}"], "at least two")]
    for specs, message in cases:
        assert compare_robustness.main(["--out", out, *specs]) == 2
        err = capsys.readouterr().err
        assert message in err and err.count("\n") == 1
    assert not (tmp_path / "out").exists()
