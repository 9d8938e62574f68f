"""experiments.dagger_curves on hand-written run directories: the series read back as written,
the figure drawn, bad arguments refused in one line."""

import json

import numpy as np

from experiments import dagger_curves


def fake_run(folder, seed):
    folder.mkdir()
    (folder / "config.json").write_text("{}")
    rng = np.random.default_rng(seed)
    records = []
    for i in range(1, 6):
        r = {"iteration": i, "bc/loss": float(rng.uniform(1e-3, 1e-2)),
             "student/success": None if i == 1 else float(rng.uniform()),
             "student/collision": None if i == 1 else float(rng.uniform())}
        if i % 2 == 0:
            r["eval/success_rate"], r["eval/collision_rate"] = float(rng.uniform()), 0.1
        records.append(r)
    (folder / "metrics.jsonl").write_text("\n".join(json.dumps(r) for r in records))
    return records


def test_curves_are_the_records(tmp_path):
    seed = int(np.random.default_rng().integers(1 << 30))
    records = fake_run(tmp_path / "a", seed)
    out = tmp_path / "out"
    assert dagger_curves.main(["--out", str(out), f"s0={tmp_path / 'a'}"]) == 0
    curves = json.loads((out / "curves.json").read_text())["s0"]
    assert curves["bc/loss"] == [[r["iteration"], r["bc/loss"]] for r in records]
    assert [i for i, _ in curves["student/success"]] == [2, 3, 4, 5]
    assert [i for i, _ in curves["eval/success_rate"]] == [2, 4]
    assert (out / "curves.png").stat().st_size > 0


def test_bad_arguments_one_line(tmp_path, capsys):
    assert dagger_curves.main(["--out", str(tmp_path), "no-label"]) == 2
    assert dagger_curves.main(["--out", str(tmp_path), f"x={tmp_path / 'missing'}"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and all(line.startswith("error: ") for line in err)
