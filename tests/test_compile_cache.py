"""The persistent compilation cache of the command lines (`mjxnav.cli.compile_cache`): which
folder it picks, and that a second training of the same config loads its programs from it."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from mjxnav.cli import compile_cache
from mjxnav.errors import UsageError


def test_flags_are_taken_off_the_command_line():
    rest, choice = compile_cache.pop_flags(["--preset", "tiny", "--compile-cache", "/x", "--seed", "1"])
    assert rest == ["--preset", "tiny", "--seed", "1"] and choice == "/x"
    assert compile_cache.pop_flags(["--compile-cache=/y", "--no-compile-cache"])[1] == "off"
    assert compile_cache.pop_flags(["--seed", "1"]) == (["--seed", "1"], None)
    with pytest.raises(UsageError, match="--compile-cache needs a folder"):
        compile_cache.pop_flags(["--compile-cache"])


def test_which_folder(monkeypatch, tmp_path):
    monkeypatch.setenv("JAX_COMPILATION_CACHE_DIR", str(tmp_path / "jax"))
    monkeypatch.setenv("MJXNAV_COMPILE_CACHE", str(tmp_path / "ours"))
    assert compile_cache.resolve("off") is None
    assert compile_cache.resolve(str(tmp_path / "flag")) == tmp_path / "flag"
    assert compile_cache.resolve() == tmp_path / "jax"  # jax's own variable, already set, wins
    monkeypatch.delenv("JAX_COMPILATION_CACHE_DIR")
    assert compile_cache.resolve() == tmp_path / "ours"
    monkeypatch.setenv("MJXNAV_COMPILE_CACHE", "off")
    assert compile_cache.resolve() is None
    monkeypatch.delenv("MJXNAV_COMPILE_CACHE")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert compile_cache.default_dir() == tmp_path / "xdg" / "mjxnav" / "xla"
    assert compile_cache.resolve() is None  # a CPU-only machine: off unless asked (see module)


def _train(run_dir: Path, cache: Path) -> dict:
    env = {k: v for k, v in os.environ.items() if not k.startswith("JAX_COMPILATION_CACHE")}
    out = subprocess.run([sys.executable, "-m", "mjxnav.train", "--preset", "tiny", "--run-dir",
                          str(run_dir), "--compile-cache", str(cache), "--eval-every-chunks", "1"],
                         capture_output=True, text=True, timeout=600, env=env, check=False)
    assert out.returncode == 0, out.stderr[-2000:]
    return json.loads((run_dir / "summary.json").read_text())


@pytest.mark.slow
def test_second_run_loads_its_programs_from_the_cache(tmp_path):
    """The tiny training twice in fresh processes on a fresh cache folder: the first fills it,
    the second finds its programs there and its first chunk (compilation) is much shorter."""
    cache = tmp_path / "xla"
    first = _train(tmp_path / "a", cache)
    assert any(cache.iterdir()), "the first run wrote nothing to the cache"
    second = _train(tmp_path / "b", cache)
    print(f"first chunk: {first['compile_s']:.1f} s cold, {second['compile_s']:.1f} s from the "
          f"cache; command {first['since_start_s']:.1f} s -> {second['since_start_s']:.1f} s")
    assert second["compile_s"] < 0.6 * first["compile_s"]
    assert second["since_start_s"] < first["since_start_s"]
