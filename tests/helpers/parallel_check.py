"""Run by test_parallel.py in a fresh process with 2 host devices: one chunk of PPO on 1 device
and the same global batch split over 2 must give the same parameters."""

import json
import sys

import jax
import numpy as np

from mjxnav.learn import ppo
from mjxnav.config import preset
from mjxnav.task.env import NavEnv


def main() -> None:
    assert len(jax.devices()) == 2, jax.devices()
    cfg = preset("tiny")  # full-batch epochs: the split batch gives exactly the same update
    assert cfg.ppo.num_minibatches == 1
    env = NavEnv(cfg.env)
    single = ppo.make_train(cfg, env)
    double = ppo.make_parallel_train(cfg, env, jax.devices()[:2])
    key = jax.random.PRNGKey(int(sys.argv[1]) if len(sys.argv) > 1 else 0)
    s1, m1 = single.train_chunk(single.init(key))
    s2, m2 = double.train_chunk(double.init(key))
    assert double.num_devices == 2
    assert s2.env_state.obs.sharding.num_devices == 2, "env state should be split over devices"
    p1, p2 = jax.device_get(s1.params), double.to_host(s2).params
    worst = max(float(np.max(np.abs(a - b))) for a, b in zip(jax.tree.leaves(p1), jax.tree.leaves(p2)))
    scale = max(float(np.max(np.abs(a))) for a in jax.tree.leaves(p1))
    loss = (float(np.mean(m1["ppo/loss"])), float(np.mean(m2["ppo/loss"])))
    episodes = (float(np.sum(m1["episode/count"])), float(np.sum(m2["episode/count"])))
    # A checkpoint round trip places a host state back onto the two devices.
    s3, _ = double.train_chunk(double.to_device(double.to_host(s2)))
    print(json.dumps({"worst_param_diff": worst, "param_scale": scale, "loss": loss,
                      "episodes": episodes, "steps_after_resume": int(s3.env_steps)}))


if __name__ == "__main__":
    main()
