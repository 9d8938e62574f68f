"""Data-parallel training on 2 host devices reproduces single-device training."""

import pytest
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np


@pytest.mark.slow
def test_two_devices_match_one(fresh_seed):
    seed = fresh_seed % 2**20
    env = {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=2",
           "JAX_PLATFORMS": "cpu"}
    out = subprocess.run([sys.executable, str(Path(__file__).parent / "helpers" / "parallel_check.py"), str(seed)],
                         capture_output=True, text=True, env=env, timeout=900)
    assert out.returncode == 0, out.stderr[-3000:]
    result = json.loads(out.stdout.strip().splitlines()[-1])
    print(f"seed {seed}: {result}")
    assert result["worst_param_diff"] <= 1e-4 * max(1.0, result["param_scale"])
    np.testing.assert_allclose(*result["loss"], rtol=1e-4, atol=1e-5)
    assert result["episodes"][0] == result["episodes"][1]
    assert result["steps_after_resume"] == 2 * 2 * 16 * 16
