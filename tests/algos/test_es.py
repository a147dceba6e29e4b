"""ES: two seeds under jit(vmap) learn a two-context bandit, linear or MLP; its config."""

import pytest

from pgjax.algos import es
from tests.algos import bandit

STEPS = 30 * 16 * 4 * 2  # 30 generations of 16 members × 4 episodes × 2 steps


def test_two_seeds_learn_both_contexts_of_a_bandit():
    bandit.check_search_learns_both_contexts(
        es,
        es.ESConfig(
            total_timesteps=STEPS, population_size=16, num_episodes=4, sigma=0.5, learning_rate=0.2
        ),
    )


def test_an_mlp_policy_learns_both_contexts_too():
    # at key 0 both initial MLP policies already pick both right arms (a greedy MLP head
    # often does on a two-context bandit), which would leave the run nothing to show
    bandit.check_search_learns_both_contexts(
        es,
        es.ESConfig(
            total_timesteps=STEPS,
            population_size=16,
            num_episodes=4,
            sigma=0.5,
            learning_rate=0.2,
            network="mlp",
            hidden=(8,),
        ),
        seed=1,
    )


@pytest.mark.parametrize(
    "fields, field",
    [
        (dict(population_size=7), "population_size"),
        (dict(sigma=0.0), "sigma"),
        (dict(fitness_shaping="ranks"), "fitness_shaping"),
    ],
)
def test_bad_config_values_name_the_field(fields, field):
    with pytest.raises(ValueError, match=f"ESConfig.{field}"):
        es.ESConfig(**fields)
