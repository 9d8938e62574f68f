"""The scenario registry: a registered generator is accepted everywhere a name is."""


import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjxnav import scenarios
from mjxnav.sim import arena
from mjxnav.cli import evaluate
from mjxnav.config import ArenaConfig, ConfigError, EnvConfig, TrainConfig, validate
from mjxnav.task.env import NavEnv

BUILT_IN = ("random", "6x6", "9x9", "12x12", "open", "env1", "env2", "env3", "env4")


def corridor(cfg: ArenaConfig, key, length_m: float = 5.0):
    """A 6 m square whose interior wall is replaced by nothing: start and goal on a line."""
    layout = arena.square_layout(cfg, key, 6.0)
    walls = layout.wall_valid.at[4:6].set(False)
    return layout.replace(wall_valid=walls, wall_center=jnp.where(
        walls[:, None], layout.wall_center, arena.empty_layout(cfg).wall_center))


@pytest.fixture
def registered():
    scenarios.register_scenario("corridor-test", corridor, kwargs={"length_m": 4.0},
                                description="test corridor")
    yield "corridor-test"
    scenarios.unregister_scenario("corridor-test")
    arena._generator.cache_clear()


def test_built_ins_in_order():
    assert scenarios.names()[:len(BUILT_IN)] == BUILT_IN
    assert [n for n in BUILT_IN if scenarios.get(n).fixed] == ["env1", "env2", "env3", "env4"]
    assert [n for n in BUILT_IN if scenarios.get(n).places_cylinders] == ["random", "env1"]
    # The training mixes' dense share comes after the paper's scenarios.
    assert scenarios.names()[len(BUILT_IN)] == "random-dense"
    assert scenarios.get("random-dense").places_cylinders
    # Then the wall-size study's test rooms and unseen Table 3 (experiments/wall_size_decisive.py).
    study = ("rooms-6", "rooms-9", "rooms-12", "rooms-6-12", "env1u", "env2u", "env3u", "env4u",
             "table3-unseen")
    assert scenarios.names()[len(BUILT_IN) + 1:len(BUILT_IN) + 1 + len(study)] == study
    assert [n for n in study if scenarios.get(n).fixed] == ["env1u", "env2u", "env3u", "env4u"]
    assert not any(scenarios.get(n).places_cylinders for n in study[:4])


def test_registered_scenario_is_accepted_everywhere(registered, fresh_seed):
    assert registered in scenarios.names()
    validate(TrainConfig(env=EnvConfig(scenario=f"6x6:1,{registered}:1"), eval_scenario=registered))
    assert evaluate.parse_scenarios(f"6x6,{registered}") == ("6x6", registered)
    key = jax.random.PRNGKey(fresh_seed)
    layout = arena.scenario(registered, key)
    np.testing.assert_array_equal(layout.wall_valid[4:6], [False, False])
    env = NavEnv(EnvConfig(scenario=registered, backend="rigid", episode_steps=5))
    state = jax.jit(env.reset)(key)
    assert np.all(np.isfinite(state.obs))


def test_unknown_names_name_the_field():
    with pytest.raises(ConfigError, match="env.scenario must name scenarios from random, 6x6"):
        validate(TrainConfig(env=EnvConfig(scenario="maze")))
    with pytest.raises(ConfigError, match="eval_scenario"):
        validate(TrainConfig(eval_scenario="maze"))
    with pytest.raises(ValueError, match="--scenarios must list names"):
        evaluate.parse_scenarios("6x6,maze")
    with pytest.raises(ConfigError, match="scenario must be one of"):
        arena.scenario("maze")
    with pytest.raises(KeyError, match="maze"):
        scenarios.get("maze")


@pytest.mark.parametrize("name", ["", "a,b", "a:1", "two words"])
def test_bad_names_are_refused(name):
    with pytest.raises(ValueError, match="scenario name"):
        scenarios.register_scenario(name, corridor)


def test_taken_names_need_replace(registered):
    with pytest.raises(ValueError, match="already registered"):
        scenarios.register_scenario(registered, corridor)
    scenarios.register_scenario(registered, corridor, replace=True)
    with pytest.raises(ValueError, match="callable"):
        scenarios.register_scenario("x-test", 3)
