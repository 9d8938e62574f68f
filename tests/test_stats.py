"""mjxnav.evaluation.stats over seeds, and the per-episode chunk means: by hand and against scipy."""

import math

import numpy as np
import pytest
from scipy import stats as scipy_stats

from mjxnav.evaluation import stats
from mjxnav.learn import loop


def test_seed_interval_by_hand():
    # Three seeds 0.2 / 0.3 / 0.4: mean 0.3, s = 0.1, t(0.975, 2) = 4.302653, half 0.248414.
    mean, lo, hi = stats.seed_interval([0.2, 0.3, 0.4])
    assert mean == pytest.approx(0.3)
    assert (lo, hi) == pytest.approx((0.3 - 0.2484137, 0.3 + 0.2484137), abs=1e-6)
    mean, lo, hi = stats.seed_interval([0.7])
    assert mean == 0.7 and math.isnan(lo) and math.isnan(hi)
    with pytest.raises(ValueError, match="one value per seed"):
        stats.seed_interval([])


def test_seed_intervals_against_scipy(fresh_seed):
    rng = np.random.default_rng(fresh_seed)
    a = rng.uniform(0.0, 1.0, int(rng.integers(2, 9)))
    b = rng.uniform(0.0, 1.0, int(rng.integers(2, 9)))
    mean, lo, hi = stats.seed_interval(a)
    ref = scipy_stats.t.interval(0.95, a.size - 1, loc=a.mean(), scale=scipy_stats.sem(a))
    assert (mean, lo, hi) == pytest.approx((a.mean(), *ref))
    d, lo, hi = stats.seed_difference_interval(a, b)
    welch = scipy_stats.ttest_ind(a, b, equal_var=False).confidence_interval(0.95)
    assert d == pytest.approx(a.mean() - b.mean())
    assert (lo, hi) == pytest.approx((welch.low, welch.high))


def test_welch_by_hand():
    # a = (1, 2, 3), b = (2, 4): d = -1; va/na = 1/3, vb/nb = 1; se = 1.154701;
    # dof = (4/3)^2 / ((1/3)^2 / 2 + 1 / 1) = 1.6842; t(0.975, 1.6842) = 5.6466 (scipy).
    d, lo, hi = stats.seed_difference_interval([1, 2, 3], [2, 4])
    half = scipy_stats.t.ppf(0.975, (4 / 3) ** 2 / ((1 / 3) ** 2 / 2 + 1)) * math.sqrt(4 / 3)
    assert d == pytest.approx(-1.0) and (lo, hi) == pytest.approx((-1 - half, -1 + half))
    assert stats.seed_difference_interval([0.5, 0.5], [0.25, 0.25]) == (0.25, 0.25, 0.25)
    with pytest.raises(ValueError, match=">= 2 seeds"):
        stats.seed_difference_interval([0.5], [0.2, 0.3])


def test_bootstrap_over_seeds_repeats_and_brackets_the_difference(fresh_seed):
    rng = np.random.default_rng(fresh_seed)
    a, b = rng.uniform(0.5, 1.0, 5), rng.uniform(0.0, 0.5, 5)
    one = stats.seed_bootstrap_difference(a, b, seed=3)
    assert one == stats.seed_bootstrap_difference(a, b, seed=3)
    d, lo, hi = one
    assert d == pytest.approx(a.mean() - b.mean()) and lo <= d <= hi
    # The bootstrap's bounds lie inside the sample's extreme differences of means.
    assert lo >= a.min() - b.max() - 1e-12 and hi <= a.max() - b.min() + 1e-12


def test_chunk_means_weight_episodes_not_iterations(fresh_seed):
    """An iteration where no episode ended counts for nothing; the rest is weighted by count."""
    rng = np.random.default_rng(fresh_seed)
    iters = int(rng.integers(3, 12))
    counts = rng.integers(0, 5, iters).astype(float)
    counts[0] = 0.0
    success = np.where(counts > 0, rng.uniform(0, 1, iters), 0.0)
    collision = np.where(counts > 0, (1 - success) * rng.uniform(0, 1, iters), 0.0)
    timeout = np.where(counts > 0, 1 - success - collision, 0.0)
    loss = rng.normal(size=iters)
    out = loop.chunk_means({"episode/count": counts, "episode/success": success,
                            "episode/collision": collision, "episode/timeout": timeout,
                            "ppo/loss": loss})
    total = counts.sum()
    assert out["episode/count"] == total
    if total:
        assert out["episode/success"] == pytest.approx((success * counts).sum() / total)
        assert (out["episode/success"] + out["episode/collision"] + out["episode/timeout"]
                == pytest.approx(1.0))
    assert out["ppo/loss"] == pytest.approx(loss.mean())
    none = loop.chunk_means({"episode/count": np.zeros(3), "episode/success": np.zeros(3)})
    assert none["episode/success"] == 0.0
    # Members along axis 0, iterations along axis 1, as the sweep records them.
    two = loop.chunk_means({"episode/count": np.stack([counts, counts]),
                            "episode/success": np.stack([success, success])}, axis=1)
    assert two["episode/success"].shape == (2,)


def test_sweep_aggregate_reports_seed_level_beside_pooled(fresh_seed):
    """Per setting: the pooled Wilson interval over all trials and the t interval over seeds."""
    from types import SimpleNamespace

    from mjxnav.runs import sweep_report

    rng = np.random.default_rng(fresh_seed)
    n = 200
    wins = rng.integers(20, 180, 4)
    members = [SimpleNamespace(setting_name="base", seed=s) for s in range(3)]
    members.append(SimpleNamespace(setting_name="other", seed=0))
    finals = [{"trials": n, "success_rate": w / n, "collision_rate": 0.0,
               "timeout_rate": 1 - w / n, "reached_rate": w / n} for w in wins]
    groups = sweep_report.aggregate(members, finals)
    base = groups["base"]
    assert base["success_rate_seeds"] == pytest.approx(list(wins[:3] / n))
    assert base["success_ci95"] == pytest.approx(stats.wilson_interval(int(wins[:3].sum()), 3 * n))
    assert base["success_ci95_seeds"] == pytest.approx(list(stats.seed_interval(wins[:3] / n)[1:]))
    assert all(math.isnan(v) for v in groups["other"]["success_ci95_seeds"])
