"""CEM: two seeds under jit(vmap) learn a two-context bandit; its config."""

import pytest

from pgjax.algos import cem
from tests.algos import bandit


def test_two_seeds_learn_both_contexts_of_a_bandit():
    bandit.check_search_learns_both_contexts(
        cem, cem.CEMConfig(total_timesteps=30 * 16 * 4 * 2, population_size=16, num_episodes=4)
    )


@pytest.mark.parametrize(
    "fields, field",
    [
        (dict(elite_fraction=0.0), "elite_fraction"),
        (dict(smoothing=1.0), "smoothing"),
        (dict(network="cnn"), "network"),
        (dict(max_episode_steps=0), "max_episode_steps"),
    ],
)
def test_bad_config_values_name_the_field(fields, field):
    with pytest.raises(ValueError, match=f"CEMConfig.{field}"):
        cem.CEMConfig(**fields)
