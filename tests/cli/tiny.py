"""Tiny pgjax train settings: a few updates of PPO with a linear policy, compiled in seconds;
and how a refused command line is read."""

import pytest

from pgjax import cli

TINY = [
    "--steps",
    "80",
    "--set",
    "num_envs=2",
    "--set",
    "num_steps=8",
    "--set",
    "network=linear",
    "--set",
    "num_minibatches=1",
    "--set",
    "update_epochs=1",
]
NUM_UPDATES = 5  # 80 steps / (2 envs × 8 steps)


def train_checkpointed_cartpole_run(folder) -> None:
    """A tiny PPO run on CartPole-v1 into `folder`, every checkpoint (one per 2 updates)
    kept, trained as a user would (progress on): the variance tests' run. One command, so
    that the files that study it compile the same programs (the compilation cache hits)."""
    argv = ["train", "ppo", "CartPole-v1", "--out", str(folder), *TINY]
    assert cli.main([*argv, "--checkpoint-every", "2", "--keep-checkpoints", "all"]) == 0


def refused(capsys, argv) -> str:
    """The one-line error of a refused command line (exit status 2)."""
    with pytest.raises(SystemExit) as stop:
        cli.main(argv)
    err = capsys.readouterr().err
    assert stop.value.code == 2 and err.count("\n") == 1, err
    return err
