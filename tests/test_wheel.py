"""The package as a user installs it: build the wheel (`pip wheel`, not editable), install it
into an empty folder of its own, and from another directory train the tiny preset, resume it,
and get a one-line error for bad input. The vehicle model must come from the package data
(mjxnav/assets), not from the repository's assets/ folder."""

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _pip(*args, cwd):
    return subprocess.run([sys.executable, "-m", "pip", *args], cwd=cwd, capture_output=True,
                          text=True, timeout=600)


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    """(site folder holding only the installed wheel, the wheel's file names)."""
    tmp = tmp_path_factory.mktemp("wheel")
    src = tmp / "src"  # a copy, so the build leaves nothing in the checkout
    src.mkdir()
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(ROOT / name, src / name)
    # benchmarks/ is copied too, to check that the wheel leaves it out.
    for name in ("mjxnav", "assets", "benchmarks"):
        shutil.copytree(ROOT / name, src / name, ignore=shutil.ignore_patterns("__pycache__"))
    dist = tmp / "dist"
    out = _pip("wheel", "--no-deps", "-q", str(src), "-w", str(dist), cwd=tmp)
    if out.returncode != 0:  # no package index reachable: build with the setuptools at hand
        out = _pip("wheel", "--no-deps", "--no-build-isolation", "-q", str(src), "-w", str(dist), cwd=tmp)
    assert out.returncode == 0, out.stderr[-2000:]
    wheel = next(dist.glob("mjxnav-*.whl"))
    site = tmp / "site"
    out = _pip("install", "--no-deps", "-q", "--target", str(site), str(wheel), cwd=tmp)
    assert out.returncode == 0, out.stderr[-2000:]
    import zipfile

    return site, zipfile.ZipFile(wheel).namelist()


def _python(site, cwd, *args, timeout=600):
    # The installed folder first on the path (before the editable install's finder and the
    # checkout); the dependencies come from this interpreter's environment.
    env = {**os.environ, "PYTHONPATH": str(site), "PYTHONSAFEPATH": "1"}
    env.pop("MJXNAV_ASSETS", None)
    return subprocess.run([sys.executable, *args], cwd=cwd, env=env, capture_output=True,
                          text=True, timeout=timeout)


@pytest.mark.slow
def test_wheel_ships_the_assets(installed):
    _, names = installed
    assert "mjxnav/assets/quadrotor.xml" in names
    assert not any(n.startswith(("tests/", "assets/", "benchmarks/")) for n in names)
    assert "mjxnav/bench.py" not in names  # the benchmark is not part of the library


@pytest.mark.slow
def test_installed_wheel_trains_resumes_and_reports_one_line_errors(installed, tmp_path):
    site, _ = installed
    cwd = tmp_path / "elsewhere"
    cwd.mkdir()
    out = _python(site, cwd, "-c", "import mjxnav, mjxnav.sim.quadrotor as q; "
                  "print(mjxnav.__file__); print(q.quadrotor_xml_path())")
    assert out.returncode == 0, out.stderr[-2000:]
    module, xml = out.stdout.splitlines()[-2:]
    assert Path(module).is_relative_to(site) and Path(xml) == site / "mjxnav/assets/quadrotor.xml"

    run_dir = cwd / "run"
    out = _python(site, cwd, "-m", "mjxnav.train", "--preset", "tiny", "--run-dir", "run",
                  "--eval-trials", "2", "--ppo.total-timesteps", "512")
    assert out.returncode == 0 and "Traceback" not in out.stderr, out.stderr[-3000:]
    assert (run_dir / "policy.json").is_file() and (run_dir / "summary.json").is_file()
    out = _python(site, cwd, "-m", "mjxnav.train", "--resume", "run", "--ppo.total-timesteps", "1024")
    assert out.returncode == 0 and "resuming" in out.stderr, out.stderr[-3000:]
    assert '"segments": 2' in (run_dir / "summary.json").read_text()

    out = _python(site, cwd, "-m", "mjxnav.train", "--preset", "tiny", "--run-dir", "bad",
                  "--env.reward.k-dis", "nan")
    errors = [line for line in out.stderr.splitlines() if line.startswith("error")]
    assert out.returncode == 2 and "Traceback" not in out.stderr and len(errors) == 1, out.stderr
    assert "env.reward.k_dis" in errors[0] and not (cwd / "bad").exists()
