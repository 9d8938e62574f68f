"""`--planner-set` of `mjxnav.evaluate` and `experiments.tune_planner` (issue 39's tuned
baselines): the overrides' parsing and refusals, the grid, the ranking, and (slow) a toy tuning
that resumes and whose best point `mjxnav.evaluate` reproduces."""

from __future__ import annotations

import json
import random

import pytest

from experiments import tune_planner
from mjxnav.cli import evaluate as evaluate_cli
from mjxnav.evaluation import planners_dynamic


def _one_error_line(capsys, needle):
    err = capsys.readouterr().err
    lines = [line for line in err.strip().splitlines() if line.startswith("error")]
    assert len(lines) == 1 and needle in lines[0], err
    assert "Traceback" not in err


def test_overrides_take_each_fields_type_and_reach_the_planner(fresh_seed):
    rng = random.Random(fresh_seed)
    margin, directions = round(rng.uniform(0.0, 0.3), 3), rng.randint(8, 200)
    got = planners_dynamic.parse_overrides("lidar", [f"margin_m={margin}", f"directions={directions}"])
    assert got == {"margin_m": margin, "directions": directions}
    assert isinstance(got["directions"], int) and isinstance(got["margin_m"], float)
    planner = planners_dynamic.make("lidar", **got)
    assert planner.margin_m == margin and planner.directions == directions
    assert planner.describe()["margin_m"] == margin
    horizon = round(rng.uniform(0.1, 2.0), 3)
    dyn = planners_dynamic.make("lidar-dynamic",
                                **planners_dynamic.parse_overrides("lidar-dynamic", [f"horizon_s={horizon}"]))
    assert dyn.horizon_s == horizon
    assert planners_dynamic.parse_overrides("lidar", ["heading_rad=-0.5"]) == {"heading_rad": -0.5}


_FIELD = "--planner-set must be FIELD=VALUE with FIELD a field of the lidar planner: heading_rad"


@pytest.mark.parametrize("spec, needle", [
    ("foo=1", _FIELD),
    ("margin_m", _FIELD),
    ("env_config=1", _FIELD),
    ("directions=0", "--planner-set directions must be a whole number >= 1 (got '0')"),
    ("directions=2.5", "--planner-set directions must be a whole number >= 1"),
    ("margin_m=-0.1", "--planner-set margin_m must be a finite number >= 0 (got '-0.1')"),
    ("margin_m=nan", "--planner-set margin_m must be a finite number >= 0"),
    ("margin_m=x", "--planner-set margin_m must be a finite number >= 0"),
])
def test_bad_overrides_are_refused_in_one_line(spec, needle, capsys):
    assert evaluate_cli.main(["--planner", "lidar", "--planner-set", spec]) == 2
    _one_error_line(capsys, needle)


def test_planner_set_needs_a_planner(tmp_path, capsys):
    assert evaluate_cli.main(["--policy", str(tmp_path), "--planner-set", "margin_m=0.1"]) == 2
    _one_error_line(capsys, "--planner-set sets a planner's fields: it needs --planner")


def test_the_grid_is_the_product_with_the_fixed_fields_in_every_point():
    fixed, points = tune_planner.parse_grid(
        "lidar", ["margin_m=0.05,0.1", "need_m=0.6,0.8,1"], ["cruise_mps=1.5"])
    assert fixed == {"cruise_mps": 1.5}
    assert len(points) == 6 and all(p["cruise_mps"] == 1.5 for p in points)
    assert {(p["margin_m"], p["need_m"]) for p in points} == {
        (m, n) for m in (0.05, 0.1) for n in (0.6, 0.8, 1.0)}
    with pytest.raises(ValueError, match="given twice"):
        tune_planner.parse_grid("lidar", ["margin_m=0.1", "margin_m=0.2"], [])
    with pytest.raises(ValueError, match="given twice"):
        tune_planner.parse_grid("lidar", ["margin_m=0.1"], ["margin_m=0.2"])
    with pytest.raises(ValueError, match=r"--grid must be FIELD=V1,V2"):
        tune_planner.parse_grid("lidar", ["margin_m="], [])
    with pytest.raises(ValueError, match="--grid directions must be a whole number"):
        tune_planner.parse_grid("lidar", ["directions=10,0"], [])


def test_ranking_prefers_success_then_fewer_collisions_then_fewer_timeouts(fresh_seed):
    rng = random.Random(fresh_seed)
    points = []
    for i in range(12):
        s = rng.choice([0.5, 0.7, 0.9])
        c = rng.choice([0.0, 0.05, 0.1])
        points.append({"fields": {"margin_m": i / 100}, "success_rate": s, "collision_rate": c,
                       "timeout_rate": 1 - s - c})
    ranked = tune_planner.rank(points)
    keys = [(-p["success_rate"], p["collision_rate"], p["timeout_rate"]) for p in ranked]
    assert keys == sorted(keys) and len(ranked) == 12
    # Against a hand-made order: equal success, the one with fewer collisions first.
    a = {"fields": {}, "success_rate": 0.8, "collision_rate": 0.1, "timeout_rate": 0.1}
    b = {"fields": {}, "success_rate": 0.8, "collision_rate": 0.0, "timeout_rate": 0.2}
    c = {"fields": {}, "success_rate": 0.9, "collision_rate": 0.1, "timeout_rate": 0.0}
    assert tune_planner.rank([a, b, c]) == [c, b, a]


@pytest.mark.parametrize("argv, needle", [
    (["--planner", "lidar", "--scenario", "nowhere", "--grid", "margin_m=0.1"], "--scenario must be one of"),
    (["--planner", "lidar", "--scenario", "clutter"], "--grid must be given at least once"),
    (["--planner", "lidar", "--scenario", "clutter", "--grid", "bogus=1"], "--grid must be FIELD=VALUE"),
    (["--planner", "lidar", "--scenario", "clutter", "--grid", "margin_m=0.1", "--trials", "0"], "--trials"),
])
def test_tuning_refuses_bad_input_in_one_line(argv, needle, tmp_path, capsys):
    assert tune_planner.main([*argv, "--out", str(tmp_path / "t")]) == 2
    _one_error_line(capsys, needle)
    assert not (tmp_path / "t" / "tuning.json").exists()


@pytest.mark.slow
def test_toy_tuning_resumes_and_its_best_point_is_what_evaluate_flies(tmp_path, capsys):
    out = tmp_path / "tune"
    argv = ["--planner", "lidar", "--scenario", "clutter", "--trials", "3", "--seed", "5",
            "--grid", "margin_m=0.05,0.15", "--out", str(out)]
    assert tune_planner.main(argv) == 0
    record = json.loads((out / "tuning.json").read_text())
    assert len(record["points"]) == 2 and record["ranking"][0]["fields"] == record["best"]
    assert (out / "tuning.md").read_text().count("| ") > 4
    # A rerun skips the measured points (and a tuning of other settings is refused).
    stamp = (out / "tuning.json").stat().st_mtime_ns
    assert tune_planner.main(argv) == 0
    again = json.loads((out / "tuning.json").read_text())
    assert [p["success_rate"] for p in again["points"]] == [p["success_rate"] for p in record["points"]]
    assert [p["wall_s"] for p in again["points"]] == [p["wall_s"] for p in record["points"]]
    assert (out / "tuning.json").stat().st_mtime_ns >= stamp
    capsys.readouterr()
    other = [a if a != "3" else "4" for a in argv]  # --trials 4 into the same folder
    assert tune_planner.main(other) == 2
    _one_error_line(capsys, "holds a tuning of other settings")
    # Every point flown by mjxnav.evaluate with --planner-set gives the tuning's numbers.
    for point in record["points"]:
        ev = tmp_path / f"ev{point['fields']['margin_m']}"
        flags = [a for k, v in point["fields"].items() for a in ("--planner-set", f"{k}={v}")]
        assert evaluate_cli.main(["--planner", "lidar", "--backend", "rigid", "--scenarios", "clutter",
                                  "--trials", "3", "--seed", "5", *flags, "--out", str(ev),
                                  "--no-figures"]) == 0
        doc = json.loads((ev / "results.json").read_text())
        assert doc["planner"]["margin_m"] == point["fields"]["margin_m"]
        assert doc["scenarios"]["clutter"]["success_rate"] == point["success_rate"]
        assert doc["scenarios"]["clutter"]["collision_rate"] == point["collision_rate"]
