"""The benchmark's time_to_success section (issue 40): its reading of metrics.jsonl, and a toy
run of the tiny preset on the CPU."""

import json

import pytest

from benchmarks import bench
from benchmarks.time_to_success import evaluations, time_to


def test_times_come_from_the_first_evaluation_at_the_threshold(tmp_path):
    path = tmp_path / "metrics.jsonl"
    lines = [{"iteration": 1, "env_steps": 10, "since_start_s": 5.0},
             {"iteration": 2, "env_steps": 20, "eval/success_rate": 0.5, "eval/since_start_s": 9.0},
             {"iteration": 3, "env_steps": 30, "eval/success_rate": 0.92, "eval/since_start_s": 12.0},
             {"iteration": 4, "env_steps": 40, "eval/success_rate": 0.91, "eval/since_start_s": 15.0},
             {"iteration": 4, "env_steps": 40, "final_eval": True, "eval/success_rate": 0.96,
              "eval/since_start_s": 16.0}]
    path.write_text("".join(json.dumps(r) + "\n" for r in lines))
    curve = evaluations(path)
    assert [p["env_steps"] for p in curve] == [20, 30, 40, 40] and curve[-1]["final"]
    assert time_to(curve, 0.90) == {"since_start_s": 12.0, "env_steps": 30}
    assert time_to(curve, 0.95) == {"since_start_s": 16.0, "env_steps": 40}
    assert time_to(curve, 0.99) is None


def test_flags_reach_the_settings():
    args = bench.parse_args(["--sections", "time_to_success", "--preset", "tiny", "--seeds", "3,4",
                             "--train-args", "--ppo.total-timesteps 2048 --eval-every-chunks 1"])
    s = bench.settings_from_args(args)
    assert s.tts_preset == "tiny" and s.tts_seeds == (3, 4) and s.tts_cache == "warm"
    assert s.tts_args == ("--ppo.total-timesteps", "2048", "--eval-every-chunks", "1")


@pytest.mark.slow
def test_toy_run_on_the_cpu(tmp_path):
    code = bench.main(["--quick", "--sections", "time_to_success", "--preset", "tiny", "--seeds",
                       "0", "--train-args", "--eval-every-chunks 1", "--out", str(tmp_path)])
    assert code == 0
    data = json.loads(next(tmp_path.glob("*.json")).read_text())
    section = data["sections"]["time_to_success"]
    seed = section["seeds"]["0"]
    assert seed["status"] == "ok" and len(seed["curve"]) == 2 and seed["curve"][-1]["final"]
    assert all(p["since_start_s"] > 0 for p in seed["curve"])
    assert (tmp_path / section["png"]).is_file()
    assert "## Time to success" in next(tmp_path.glob("*.md")).read_text()
