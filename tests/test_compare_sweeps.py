"""experiments.compare_sweeps: pooling of seeds by hand, and its refusals."""

import json
import math

import pytest

from experiments import compare_sweeps


def _sweep(folder, members, held_out=("random", 20, 12345)):
    """A finished sweep's three files, with members {name: (successes, collisions, cylinder)}."""
    folder.mkdir(parents=True)
    scenario, trials, seed = held_out
    results = {"members": {name: {"distinct_trials": trials, "success_rate": s / trials,
                                  "collision_rate": c / trials, "timeout_rate": 1 - (s + c) / trials,
                                  "mean_speed_mps": 1.0, "failure/collision_cylinder_rate": cyl / trials}
                           for name, (s, c, cyl) in members.items()}}
    names = list(members)
    curves = {"members": names, "eval": {"env_steps": [1e6, 2e6],
                                         "success": [[0.1] * len(names), [0.2] * len(names)],
                                         "collision": [[0.3] * len(names), [0.2] * len(names)]}}
    config = {"config": {"eval_scenario": scenario, "eval_trials": trials, "eval_seed": seed}}
    for name, doc in (("results", results), ("curves", curves), ("config", config)):
        (folder / f"{name}.json").write_text(json.dumps(doc))
    return folder


def _wilson(k, n, z=1.959963984540054):
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return centre - half, centre + half


def test_pools_seeds_across_sweeps(tmp_path):
    a = _sweep(tmp_path / "a", {"s0": (3, 5, 2), "other": (20, 0, 0)})
    b = _sweep(tmp_path / "b", {"s1": (9, 1, 1)})
    c = _sweep(tmp_path / "c", {"x-seed0": (12, 2, 0)})
    out = tmp_path / "out"
    code = compare_sweeps.main(["--out", str(out), f"v={a}:s0", f"v={b}", f"w={c}"])
    assert code == 0
    doc = json.loads((out / "comparison.json").read_text())
    v = doc["variants"]["v"]
    assert [m["name"] for m in v["members"]] == ["s0", "s1"] and v["trials"] == 40
    assert v["success_rate"] == pytest.approx(12 / 40)
    assert v["success_ci95"] == pytest.approx(_wilson(12, 40), abs=1e-6)
    assert v["collision_rate"] == pytest.approx((5 / 20 + 1 / 20) / 2)
    assert v["failure_rates"]["collision_cylinder"] == pytest.approx((2 / 20 + 1 / 20) / 2)
    assert doc["variants"]["w"]["success_rate"] == pytest.approx(12 / 20)
    md = (out / "comparison.md").read_text()
    assert "| v | 2 | 30.0 % | 15.0 / 45.0 |" in md and "| w | 1 | 60.0 % | 60.0 |" in md
    assert (out / "comparison.png").stat().st_size > 0


def test_refuses_what_cannot_be_compared(tmp_path, capsys):
    a = _sweep(tmp_path / "a", {"s0": (3, 5, 2)})
    b = _sweep(tmp_path / "b", {"s1": (9, 1, 1)}, held_out=("random", 20, 7))
    out = str(tmp_path / "out")
    for args, message in (([f"v={a}", f"v={b}"], "different held-out layouts"),
                          ([f"v={a}:nope"], "has no member 'nope'"),
                          ([f"v={tmp_path / 'missing'}"], "is not a finished sweep"),
                          (["novariant"], "VARIANT=SWEEP_DIR[:MEMBER]")):
        assert compare_sweeps.main(["--out", out, *args]) == 2
        err = capsys.readouterr().err
        assert message in err and err.count("\n") == 1
