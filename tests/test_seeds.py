"""The test suite's own contract: a test that drew a fresh seed can be replayed from its failure."""

import pytest
import os
import shutil
import subprocess
import sys
from pathlib import Path

FAILING = '''
def test_draws(fresh_seed):
    print("drew", fresh_seed)
    assert fresh_seed < 0
'''


def _run(tmp_path, seed=None):
    here = Path(__file__).parent
    shutil.copy(here / "conftest.py", tmp_path / "conftest.py")
    shutil.copytree(here / "helpers", tmp_path / "helpers", dirs_exist_ok=True,
                    ignore=shutil.ignore_patterns("__pycache__"))
    (tmp_path / "test_draw.py").write_text(FAILING)
    env = {k: v for k, v in os.environ.items() if k != "MJXNAV_TEST_SEED"}
    if seed is not None:
        env["MJXNAV_TEST_SEED"] = seed
    return subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "test_draw.py"],
                          cwd=tmp_path, capture_output=True, text=True, env=env, timeout=300)


@pytest.mark.slow
def test_failure_prints_the_replay_command_and_the_variable_fixes_the_seed(tmp_path):
    out = _run(tmp_path)
    assert out.returncode == 1, out.stdout[-2000:]
    line = next(x for x in out.stdout.splitlines() if "MJXNAV_TEST_SEED=" in x)
    seed = line.split("MJXNAV_TEST_SEED=")[1].split()[0]
    assert 'pytest "test_draw.py::test_draws"' in line and f"drew {seed}" in out.stdout
    again = _run(tmp_path, seed)
    assert f"drew {seed}" in again.stdout and f"MJXNAV_TEST_SEED={seed} " in again.stdout
    bad = _run(tmp_path, "abc")
    assert bad.returncode != 0 and "MJXNAV_TEST_SEED must be a whole number" in bad.stdout + bad.stderr
