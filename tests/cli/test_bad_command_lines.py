"""Every bad command line ends in one line naming the problem, exit status 2, no traceback."""

import pathlib

import pytest

from pgjax import cli, output
from tests.cli.tiny import TINY

EXISTING_FILE = pathlib.Path(__file__)  # a file that exists, where a folder is wanted
BAD = [
    # train: names
    (["train", "sac", "CartPole-v1"], ["ALGO", "unknown algorithm 'sac'", "ppo"]),
    (["train", "pp0", "CartPole-v1"], ["did you mean 'ppo'"]),
    (["train", "ppo", "NoSuchEnv-v0"], ["ENV", "unknown environment", "pgjax envs"]),
    (["train", "ppo", "CartPol-v1"], ["did you mean 'CartPole-v1'"]),
    (["train", "ppo", "cartpole"], ["did you mean 'CartPole-v1'"]),
    # train: the algorithm cannot act in that env
    (
        ["train", "offpolicy_ac", "Pendulum-v1"],
        ["offpolicy_ac", "discrete", "Pendulum-v1", "continuous"],
    ),
    (
        ["train", "actor_critic", "Pendulum-v1", "--set", "actor_weight=q"],
        ["actor_weight='q'", "discrete"],
    ),
    (
        ["train", "actor_critic", "Breakout-MinAtar", "--set", "value_critic=linear"],
        ["flat observations"],
    ),
    # train: --set
    (["train", "ppo", "CartPole-v1", "--set", "lr=0.1"], ["no field 'lr'", "learning_rate"]),
    (["train", "ppo", "CartPole-v1", "--set", "learning_rate"], ["NAME=VALUE", "learning_rate="]),
    (["train", "ppo", "CartPole-v1", "--set", "gama=0.9"], ["did you mean 'gamma'"]),
    (["train", "a2c", "CartPole-v1", "--set", "gae=1"], ["gae_lambda (float)", "n (int)"]),
    (["train", "ppo", "CartPole-v1", "--set", "num_envs=two"], ["num_envs", "int"]),
    (["train", "ppo", "CartPole-v1", "--set", "num_envs=2.5"], ["num_envs", "int"]),
    (["train", "ppo", "CartPole-v1", "--set", "num_envs=0"], ["num_envs", "positive int"]),
    (["train", "ppo", "CartPole-v1", "--set", "anneal_lr=maybe"], ["anneal_lr", "bool"]),
    (["train", "ppo", "CartPole-v1", "--set", "gamma=2"], ["gamma", "[0, 1]"]),
    (["train", "ppo", "CartPole-v1", "--set", "gamma=nan"], ["gamma", "float"]),
    (["train", "ppo", "CartPole-v1", "--set", "learning_rate=-1"], ["learning_rate", "> 0"]),
    (["train", "ppo", "CartPole-v1", "--set", "ent_coef=-0.1"], ["ent_coef", "≥ 0"]),
    (["train", "ppo", "CartPole-v1", "--set", "network=cnn"], ["mlp", "linear"]),
    (["train", "ppo", "CartPole-v1", "--set", "activation=gelu"], ["activation", "relu"]),
    (["train", "ppo", "CartPole-v1", "--set", "hidden=a,b"], ["hidden", "int"]),
    (["train", "ppo", "CartPole-v1", "--set", "num_minibatches=3"], ["num_minibatches"]),
    (["train", "es", "CartPole-v1", "--set", "population_size=5"], ["population_size", "even"]),
    (["train", "cem", "CartPole-v1", "--set", "elite_fraction=0"], ["elite_fraction", "(0, 1]"]),
    (["train", "reinforce", "CartPole-v1", "--set", "baseline=magic"], ["baseline", "learned"]),
    (["train", "a3c", "CartPole-v1", "--set", "staleness=-1"], ["staleness", "≥ 0"]),
    (["train", "impala", "CartPole-v1", "--set", "correction=retrace"], ["correction", "'vtrace'"]),
    # train: other options
    (["train", "ppo", "CartPole-v1", "--seeds", "0"], ["--seeds", "positive int"]),
    (["train", "ppo", "CartPole-v1", "--seed", "-1"], ["--seed", "≥ 0"]),
    (["train", "ppo", "CartPole-v1", "--steps", "many"], ["--steps", "positive int"]),
    (["train", "ppo", "CartPole-v1", "--steps", "10"], ["total_timesteps", "at least one"]),
    (["train", "ppo", "CartPole-v1", "--checkpoint-every", "5"], ["--out"]),
    (
        ["train", "ppo", "CartPole-v1", "--checkpoint-every", "0", "--out", "x"],
        ["--checkpoint-every", "positive int"],
    ),
    (["train", "ppo", "CartPole-v1", "--keep-checkpoints", "3"], ["--checkpoint-every"]),
    (
        [
            "train",
            "ppo",
            "CartPole-v1",
            "--out",
            "{tmp}",
            "--checkpoint-every",
            "2",
            "--keep-checkpoints",
            "some",
        ],
        ["--keep-checkpoints", "'all'"],
    ),
    (["train", "ppo", "CartPole-v1", "--steps", "9", "--set", "total_timesteps=9"], ["--steps"]),
    (["train", "ppo", "CartPole-v1", "--devices", "64"], ["--devices 64", "available"]),
    (["train", "ppo", "CartPole-v1", "--devices", "none"], ["--devices", "positive int"]),
    (["train", "ppo", "CartPole-v1", "--env-shards", "64"], ["--env-shards", "divisor"]),
    # train: outputs, checked before anything compiles
    (
        ["train", "ppo", "CartPole-v1", "--out", str(EXISTING_FILE)],
        ["--out", "exists and is not a folder"],
    ),
    (["train", "ppo", "CartPole-v1", "--out", "/proc/pgjax-run"], ["--out", "cannot create"]),
    (["train", "ppo", "CartPole-v1", "--out", "{readonly}/run"], ["--out", "cannot"]),
    # eval
    (["eval", "{tmp}/missing"], ["DIR", "no such file"]),
    (["eval", "{tmp}"], ["DIR", "no policy.msgpack"]),
    (["eval", str(EXISTING_FILE)], ["DIR", "not a pgjax-policy/1 file"]),
    (["eval", "{tmp}", "--episodes", "0"], ["--episodes", "positive int"]),
    # variance
    (["variance", "ShortCorridor", "--estimators", "magic"], ["magic", "reward_to_go"]),
    (["variance", "ShortCorridor", "--samples", "100"], ["--episodes"]),
    (["variance", "ShortCorridor", "--checkpoint", "runs"], ["--theta"]),
    (["variance", "ShortCorridor", "--repeats", "1"], ["--repeats", "≥ 3"]),
    (["variance", "ShortCorridor", "--episodes", "0"], ["--episodes", "positive ints"]),
    (["variance", "ShortCorridor", "--theta", "init"], ["--theta init", "tabular"]),
    (["variance", "CartPole-v1", "--episodes", "10"], ["--samples"]),
    (["variance", "CartPole-v1", "--samples", "100"], ["--samples", "multiples of"]),
    (
        ["variance", "CartPole-v1", "--checkpoint", "{tmp}/missing"],
        ["--checkpoint", "no such file"],
    ),
    (
        ["variance", "CartPole-v1", "--checkpoint", str(EXISTING_FILE)],
        ["--checkpoint", "not a pgjax"],
    ),
    (["variance", "NoSuchEnv-v0"], ["unknown environment", "pgjax envs"]),
    (["variance", "ShortCorridor", "--theta", "1"], ["random"]),
    (["variance", "ShortCorridor", "--json", "/proc/pgjax/v.json"], ["--json", "cannot"]),
    (["variance", "ShortCorridor", "--plot", "{tmp}"], ["--plot", "is a folder"]),
    (["variance", "ShortCorridor", "--out", str(EXISTING_FILE)], ["--out", "not a folder"]),
    # issue 30: off-policy data
    (["variance", "ShortCorridor", "--behaviour", "mixture:2"], ["--behaviour", "mixture:EPS"]),
    (
        ["variance", "ShortCorridor", "--behaviour", "lag:1.5"],
        ["--behaviour", "lag:K", "'lag:1.5'"],
    ),
    (["variance", "ShortCorridor", "--behaviour", "greedy"], ["--behaviour", "uniform, mixture"]),
    (
        ["variance", "ShortCorridor", "--behaviour", "lag:2", "--estimators", "gae(0)"],
        ["--behaviour lag:2", "no off-policy estimator", "vtrace(1,1)"],
    ),
    (
        ["variance", "CartPole-v1", "--behaviour", "mixture:0.2"],
        ["--behaviour", "tabular", "--behaviour-checkpoint"],
    ),
    (
        ["variance", "ShortCorridor", "--behaviour-checkpoint", "{tmp}"],
        ["--behaviour-checkpoint", "gymnax", "--behaviour"],
    ),
    (
        ["variance", "CartPole-v1", "--behaviour-checkpoint", "{tmp}/missing"],
        ["--behaviour-checkpoint", "--checkpoint FILE"],
    ),
    (
        ["variance", "LQG", "--behaviour-checkpoint", "{tmp}/missing"],
        ["--behaviour-checkpoint", "score-function"],
    ),
    # bench and the command itself
    ([], ["COMMAND"]),
    (["fly"], ["invalid choice", "train"]),
    (["bench", "speed"], ["no benchmark 'speed'", "estimators", "variance"]),
    (["bench", "estimator"], ["did you mean 'estimators'"]),
    # issue 29, pgjax train: counts beyond what the program counts, values that are not
    # usable, abbreviations, a path too long to look up
    (["train", "ppo", "CartPole-v1", "--steps", "1e100"], ["--steps 1e+100", "int32"]),
    (["train", "ppo", "CartPole-v1", "--steps", "1e12"], ["--steps 1,000,000,000,000", "int32"]),
    (["train", "ppo", "CartPole-v1", "--seed", "2147483647", "--seeds", "2"], ["--seed", "int32"]),
    (["train", "ppo", "CartPole-v1", "--set", "gamma=inf"], ["gamma", "finite", "'inf'"]),
    (["train", "ppo", "CartPole-v1", "--set", "gamma=1e999"], ["gamma", "finite", "range"]),
    (["train", "ppo", "CartPole-v1", "--set", "hidden="], ["no value for hidden", "hidden=()"]),
    (["train", "ppo", "CartPole-v1", "--set", "gamma=.9", "--set", "gamma=.8"], ["gamma", "twice"]),
    (["train", "ppo", "CartPole-v1", "--env", "CartPole-v1"], ["unrecognized", "--env"]),
    (["train", "ppo", "CartPole-v1", "--out", "{tmp}/" + "a" * 300], ["--out", "too long"]),
    # --- issue 29, the front door's last edges: variance, eval, outputs (edges) ---
    # two repeats printed "1314 ± 0": no standard error of a spread from two
    (["variance", "ShortCorridor", "--repeats", "2"], ["--repeats", "≥ 3", "± 0"]),
    (["variance", "LQG", "--repeats", "2"], ["--repeats", "≥ 3"]),
    # the figure's format, checked before the study (it was a matplotlib traceback after)
    (["variance", "ShortCorridor", "--plot", "{tmp}/out.txt"], ["--plot", "PNG", ".txt"]),
    (["variance", "ShortCorridor", "--out", "{tmp}/o", "--plot", "v.pdf"], ["--plot", ".pdf"]),
    # an --out folder another process holds
    (
        ["variance", "ShortCorridor", "--out", "{locked}"],
        ["--out", "in use by another pgjax process (pid "],
    ),
    (
        ["train", "ppo", "CartPole-v1", "--out", "{locked}"],
        ["--out", "in use by another pgjax process (pid "],
    ),
    (
        ["train", "ppo", "CartPole-v1", "--sweep", "gamma=0.9,0.99", "--out", "{locked}"],
        ["--out", "in use by another pgjax process (pid "],
    ),
    # --- end of edges ---
]
# issue 29, sweeps: input a sweep used to drop silently, refused before anything compiles
BAD += [
    (
        [
            "train",
            "ppo",
            "CartPole-v1",
            "--sweep",
            "learning_rate=1e-3,3e-4",
            "--set",
            "learning_rate=0.1",
        ],
        ["--sweep learning_rate", "--set learning_rate=0.1", "once"],
    ),
    (
        ["train", "ppo", "CartPole-v1", "--sweep", "total_timesteps=1024,2048", "--steps", "4096"],
        ["--sweep total_timesteps", "--steps 4096", "once"],
    ),
    (
        ["train", "ppo", "CartPole-v1", "--sweep", "learning_rate=1e-3,3e-4,0.001"],
        ["--sweep", "learning_rate=0.001 is given twice"],
    ),
    (
        ["train", "ppo", "CartPole-v1", "--sweep", "hidden=8,8/16/8,8"],
        ["--sweep", "hidden=8,8 is given twice"],
    ),
]
# issue 31, pgjax variance SequenceWorld: its options, and the others' refused on it
BAD += [
    (["variance", "SequenceWorld", "--estimators", "grpo2"], ["--estimators", "did you mean grpo"]),
    (["variance", "SequenceWorld", "--group-sizes", "1,4"], ["--group-sizes 1,4", "at least 2"]),
    (
        ["variance", "SequenceWorld", "--group-sizes", "2,3", "--budget", "64"],
        ["--budget 64", "multiple of every group size", "[3]"],
    ),
    (["variance", "SequenceWorld", "--repeats", "10"], ["--repeats", "exact", "--group-sizes"]),
    (["variance", "SequenceWorld", "--episodes", "10"], ["--episodes", "SequenceWorld"]),
    (["variance", "SequenceWorld", "--theta", "init"], ["--theta init", "0 or random"]),
    (["variance", "SequenceWorld", "--world", "hard"], ["--world", "invalid choice", "easy_hard"]),
    (["variance", "ShortCorridor", "--group-sizes", "4"], ["--group-sizes", "SequenceWorld"]),
    (["variance", "CartPole-v1", "--budget", "64"], ["--budget", "SequenceWorld", "CartPole-v1"]),
]


def test_the_table_holds_at_least_forty_bad_command_lines():
    assert len(BAD) >= 40


@pytest.fixture(scope="module")
def folders(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("bad")
    readonly = tmp / "readonly"
    readonly.mkdir()
    readonly.chmod(0o500)
    locked = tmp / "locked"  # held as another process would hold it (edges)
    locked.mkdir()
    with output.FolderLock(locked):
        yield {"tmp": str(tmp), "readonly": str(readonly), "locked": str(locked)}


@pytest.mark.parametrize("argv, names", BAD, ids=[" ".join(argv) or "(none)" for argv, _ in BAD])
def test_a_bad_command_line_ends_in_one_line_naming_the_problem(
    argv, names, folders, capsys, monkeypatch
):
    if "readonly" in " ".join(argv) and __import__("os").geteuid() == 0:
        # root writes anywhere; stand in for an unwritable folder with a failing probe
        from pgjax import output

        monkeypatch.setattr(output, "_probe", lambda folder: "Permission denied")
    argv = [arg.format(**folders) for arg in argv]
    compiled = []
    monkeypatch.setattr(
        "pgjax.runs.checkpoint.train_resumable",
        lambda *a, **k: compiled.append(1) or pytest.fail("training started"),
    )
    with pytest.raises(SystemExit) as exit_info:
        cli.main(argv)
    assert exit_info.value.code == 2
    error = capsys.readouterr().err
    assert error.count("\n") == 1 and error.startswith("pgjax"), error
    assert "Traceback" not in error
    for name in names:
        assert name in error, (name, error)
    assert not compiled


def test_tiny_settings_pass_every_check():
    """The table's lines fail for their own reason: the same command with sane options runs."""
    assert cli.main(["train", "ppo", "ShortCorridor", *TINY, "--quiet"]) == 0


# --- edges: an env that cannot be built here, in every command that makes one ---


@pytest.mark.parametrize(
    "argv",
    [["train", "ppo", "MNISTBandit-bsuite"], ["variance", "MNISTBandit-bsuite"]],
    ids=lambda argv: argv[0],
)
def test_an_env_that_needs_the_network_offline_is_one_line(argv, capsys, monkeypatch):
    import socket
    import urllib.error

    import gymnax

    def offline(name, **kwargs):
        raise urllib.error.URLError(socket.gaierror(-2, "Name or service not known"))

    monkeypatch.setattr(gymnax, "make", offline)
    with pytest.raises(SystemExit) as exit_info:
        cli.main(argv)
    error = capsys.readouterr().err
    assert exit_info.value.code == 1 and error.count("\n") == 1, error  # a fault, not usage
    assert "environment 'MNISTBandit-bsuite' cannot be built here" in error
    assert "download failed ([Errno -2] Name or service not known)" in error
