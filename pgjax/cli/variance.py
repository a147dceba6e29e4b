"""``pgjax variance ENV``: the bias and variance of gradient estimators at one policy, or
at every checkpoint of a training run (``--along-training``).

On gymnax environments the policy is the network's own initialisation for ``--seed``
(``--theta init``, the default), ``--theta 0`` (all parameters zero), or the first seed
of a ``pgjax train`` run (``--checkpoint DIR``: its final ``policy.msgpack``, or one
checkpoint file ``DIR/checkpoints/checkpoint_*.msgpack``), for every algorithm whose
policy has a critic (ppo, a2c, a3c, impala, trpo, reinforce, actor_critic). A policy without one
(es, cem, offpolicy_ac) is refused unless only the estimators that need no V are chosen
(``--estimators 'reward_to_go;episode_return'``, the default for such a policy), which
then run with V ≡ 0 (:mod:`pgjax.variance.sampled`). A point where the reference
gradient cannot be told from zero, or where most of the policy's parameters get no
gradient, is reported as degenerate (table header, JSON ``degenerate``) with a
suggestion of a point that is not.

Off-policy data: on tabular worlds ``--behaviour mixture:EPS`` (μ = (1 − EPS)π + EPS·
uniform) or ``--behaviour lag:K`` (μ = π of --theta, the target K exact-gradient updates
later) sets the behaviour of the off-policy estimators (``is_trajectory``,
``is_per_decision``, ``weighted_is``, ``truncated_is(c̄)``, ``vtrace(ρ̄,c̄)``,
``retrace(λ)``: :mod:`pgjax.variance.tabular`), the default estimators then, and the
policy gap (mean TV, mean KL, max π/μ) is printed above the table and written to the
JSON. On gymnax envs ``--checkpoint B --behaviour-checkpoint A`` (two checkpoints of one
run) estimates B's gradient from A's rollouts (``is_per_decision``,
``truncated_is(1)``, ``vtrace(1,1)``, ``vtrace(inf,inf)`` with B's critic:
:func:`pgjax.variance.sampled.off_policy_estimators`) against B's on-policy
large-sample reference of ``learned_v_baseline``.

On ``SequenceWorld`` (:mod:`pgjax.exact.sequences`: prompts, token completions, a
verifiable reward each; ``--world easy_hard`` or ``random``) the group estimators of
:mod:`pgjax.variance.sequences` (GRPO, Dr. GRPO, DAPO, GSPO, RLOO, …) are compared at
each group size G (``--group-sizes``, default 2,4,8,16) by their exact moments: the
cosine and norm ratio of E[ĝ] to ∇J, tr Cov of one group's estimate, and the SNR and
MSE for ``--budget`` completions per estimate. Nothing is sampled.

On continuous-action environments that can be differentiated (LQG, Pendulum-v1,
MountainCarContinuous-v0) the pathwise estimators of :mod:`pgjax.variance.pathwise`
(``pathwise``, ``pathwise_truncated(k)``, ``pathwise_no_dynamics``, ``score_function``,
``score_function_baseline``, ``alpha_mixture(a)``, ``inverse_variance_mixture``) are
compared instead, from n trajectories (``--episodes``) of H steps (``--horizon``, one or
several), whenever ``--horizon`` is given, ``--estimators`` names them, or on LQG by
default: against the exact gradient on LQG (``--theta 0``: K = 0, σ = 1, or
``random``), against a large-sample reference of ``--reference-estimator`` elsewhere.
The table is one block per H; the figure plots variance and cosine against n (at the
largest H) and against H (at the largest n).

:func:`run` builds one validated :func:`request` (a :class:`PointStudy`,
:class:`PathwiseStudy` or :class:`AlongTrainingStudy`: every option checked, outputs
last), then runs its steps: :func:`prepare_outputs` (``--out DIR`` held against other
pgjax processes), estimate, print the table, write the JSON and the PNG. Ctrl-C at any
point is one line, exit status 130 (:mod:`pgjax.cli._signals`).
"""

from __future__ import annotations

import argparse
import dataclasses
import pathlib
import sys
import time
from collections.abc import Callable, Mapping
from typing import TYPE_CHECKING

from pgjax.cli import _options, _signals

if TYPE_CHECKING:
    from pgjax.exact import SequenceWorld
    from pgjax.runs.store import SavedPolicy
    from pgjax.variance import Family, pathwise, sampled, tabular

TABULAR_DEFAULT = (
    "episode_return",
    "reward_to_go",
    "reward_to_go_gamma_t",
    "mean_baseline",
    "optimal_baseline",
    "true_v_baseline",
    "learned_v_baseline",
    "n_step(4)",
    "gae(0)",
    "gae(0.9)",
    "qac_true_q",
)
TABULAR_OFF_POLICY_DEFAULT = (
    "is_trajectory",
    "is_per_decision",
    "weighted_is",
    "truncated_is(1)",
    "vtrace(1,1)",
    "vtrace(inf,inf)",
    "retrace(1)",
)
SEQUENCE_WORLDS = ("easy_hard", "random")
SEQUENCE_GROUP_SIZES, SEQUENCE_BUDGET = (2, 4, 8, 16), 64  # pgjax.variance.sequences'
GYMNAX_SIZES, ALONG_SIZES = [1024, 8192, 65536], [512, 4096, 32768]
CONTINUOUS_EPISODES, CONTINUOUS_HORIZONS = [8, 32, 128], [5, 20, 50]
ROLLOUT_STEPS = 128
MIN_REPEATS = 3  # two repeats give no standard error of a spread
SUGGESTION = (
    "compare estimators at a point that is not: --theta init (the network's "
    "random initialisation for --seed) or --checkpoint DIR of a pgjax train run"
)


def add_parser(commands: argparse._SubParsersAction) -> argparse.ArgumentParser:
    from pgjax.variance import pathwise, sampled, sequences, tabular

    variance = commands.add_parser(
        "variance",
        help="compare the bias and variance of gradient estimators",
        description="Compare policy-gradient estimators at one policy: bias against a "
        "reference gradient (exact on pgjax's tabular worlds, a very-large-"
        "sample mean elsewhere), covariance trace, SNR and cosine similarity, "
        "each with a standard error, over sample sizes; or, with "
        "--along-training, at every checkpoint of a training run. Ctrl-C stops it "
        "(exit status 130).",
        epilog="estimators on tabular worlds: "
        + ", ".join(tabular.names())
        + "\nestimators elsewhere: "
        + ", ".join(sampled.names())
        + "\n(with --behaviour-checkpoint: "
        + ", ".join(sampled.OFF_POLICY)
        + ")"
        + "\n(policies without a critic: "
        + ", ".join(sampled.WITHOUT_CRITIC)
        + ")"
        + "\npathwise estimators on LQG, Pendulum-v1, MountainCarContinuous-v0 "
        "(with --horizon): "
        + ", ".join(pathwise.names())
        + "\ngroup estimators on SequenceWorld: "
        + ", ".join(sequences.names()),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    variance.add_argument(
        "env",
        metavar="ENV",
        help="ShortCorridor, AliasedGridworld, RockPaperScissors, OneStepMDP "
        "(exact reference), SequenceWorld (group estimators, exact moments) or a "
        "gymnax name such as CartPole-v1",
    )
    _add_policy_options(variance)
    _add_sequence_options(variance)
    _add_estimator_options(variance, sampled.STUDY, pathwise.REFERENCE_ESTIMATOR)
    _add_size_options(variance)
    _add_output_options(variance)
    return variance


def _add_policy_options(variance: argparse.ArgumentParser) -> None:
    variance.add_argument(
        "--theta",
        choices=("0", "random", "init"),
        help="the policy: 0 (zero parameters: on tabular worlds the uniform "
        "policy; on gymnax networks a degenerate point), random "
        "(normal, σ 0.5, from --seed; tabular worlds) or init (gymnax "
        "envs: the network's own initialisation for --seed). Default: "
        "0 on tabular worlds, init elsewhere",
    )
    variance.add_argument(
        "--checkpoint",
        type=pathlib.Path,
        metavar="DIR",
        help="gymnax: the policy of the first seed of a `pgjax train ... "
        "--out DIR` run (its final policy), or one of its checkpoint "
        "files; instead of --theta",
    )
    variance.add_argument(
        "--along-training",
        action="store_true",
        help="with --checkpoint DIR: every checkpoint of the run (train "
        "with --checkpoint-every K --keep-checkpoints all), a large-"
        "sample reference at each; plots cosine, SNR and variance "
        "against the updates done",
    )
    variance.add_argument(
        "--behaviour",
        type=_behaviour,
        metavar="FORM",
        help="tabular worlds: the behaviour μ of the off-policy estimators: uniform "
        "(default), mixture:EPS (μ = (1 − EPS)π + EPS·uniform) or lag:K (μ = π of --theta, "
        "the target K exact-gradient updates later); the policy gap is reported. Default "
        "estimators with it: " + ";".join(TABULAR_OFF_POLICY_DEFAULT),
    )
    variance.add_argument(
        "--behaviour-checkpoint",
        type=pathlib.Path,
        metavar="FILE",
        help="gymnax, with --checkpoint FILE: the checkpoint whose policy acted; the off-"
        "policy estimators of --checkpoint's gradient from its rollouts, against "
        "--checkpoint's on-policy large-sample reference",
    )
    variance.add_argument("--seed", type=_options.int_at_least(0), default=0, metavar="S")


def _add_sequence_options(variance: argparse.ArgumentParser) -> None:
    variance.add_argument(
        "--world",
        choices=SEQUENCE_WORLDS,
        help="SequenceWorld: easy_hard (default: an easy and a hard prompt, V = 3, L = 3) "
        "or random (Bernoulli(0.3) rewards from --seed, 2 prompts, V = 3, L = 3)",
    )
    variance.add_argument(
        "--group-sizes",
        type=_options.sizes,
        metavar="G[,G…]",
        help="SequenceWorld: completions per group, each ≥ 2 (default "
        + ",".join(map(str, SEQUENCE_GROUP_SIZES))
        + ")",
    )
    variance.add_argument(
        "--budget",
        type=_options.positive_int,
        metavar="N",
        help="SequenceWorld: completions per estimate (N/G groups) for the SNR and MSE, a "
        f"multiple of every G (default {SEQUENCE_BUDGET})",
    )


def _behaviour(text: str):
    """--behaviour: uniform, mixture:EPS or lag:K."""
    from pgjax.variance import tabular

    try:
        return tabular.parse_behaviour(text)
    except ValueError as error:
        raise argparse.ArgumentTypeError(str(error)) from None


def _add_estimator_options(
    variance: argparse.ArgumentParser, study: tuple[str, ...], reference_estimator: str
) -> None:
    variance.add_argument(
        "--estimators",
        type=lambda t: [x.strip() for x in t.split(";") if x.strip()],
        metavar="A;B;…",
        help="which estimators, ';'-separated (default: "
        "ten on tabular worlds, all elsewhere, " + ";".join(study) + " with --along-training)",
    )
    variance.add_argument(
        "--reference-estimator",
        metavar="NAME",
        help="pathwise estimators off LQG: the unbiased estimator whose "
        f"large-sample mean is the reference (default {reference_estimator})",
    )
    variance.add_argument(
        "--repeats",
        type=_repeats,
        metavar="R",
        help=f"independent estimates per estimator and size, at least {MIN_REPEATS} (two "
        "give no standard error of a variance) (default 1000 tabular, 64 elsewhere, 32 "
        "with --along-training)",
    )


def _repeats(text: str) -> int:
    """--repeats: an int ≥ 3. Two repeats have one degree of freedom, spent on the
    variance itself, so the errors of tr Cov, SNR and cos(ĝ, ĝ′) would be 0."""
    try:
        return _options.int_at_least(MIN_REPEATS)(text)
    except argparse.ArgumentTypeError:
        raise argparse.ArgumentTypeError(
            f"expected an int ≥ {MIN_REPEATS}, got {text!r} (two repeats give no "
            "standard error of tr Cov, SNR or cos(ĝ, ĝ′): they would print as ± 0)"
        ) from None


def _add_size_options(variance: argparse.ArgumentParser) -> None:
    variance.add_argument(
        "--episodes",
        type=_options.sizes,
        metavar="N[,N…]",
        help="tabular: episodes per estimate, several for a curve "
        "(default 10,100,1000); pathwise estimators: trajectories "
        "of --horizon steps per estimate (default " + ",".join(map(str, CONTINUOUS_EPISODES)) + ")",
    )
    variance.add_argument(
        "--horizon",
        type=_options.sizes,
        metavar="H[,H…]",
        help="continuous-action envs: compare the pathwise estimators "
        "over trajectories of H steps, several for a curve (default "
        + ",".join(map(str, CONTINUOUS_HORIZONS))
        + ")",
    )
    variance.add_argument(
        "--samples",
        type=_options.sizes,
        metavar="N[,N…]",
        help="gymnax: state-action samples per estimate, multiples of "
        "--rollout-steps (default 1024,8192,65536; 512,4096,32768 "
        "with --along-training)",
    )
    variance.add_argument(
        "--rollout-steps",
        type=_options.positive_int,
        metavar="T",
        help="gymnax: steps of every rollout, an n-sample estimate being "
        "n/T freshly reset envs for T steps, so that every n samples "
        f"the same states (default {ROLLOUT_STEPS})",
    )
    variance.add_argument(
        "--reference-samples",
        type=_options.positive_int,
        default=1_048_576,
        metavar="N",
        help="gymnax: samples in the large-sample reference, "
        "in 16 or more repeats (its spread gives its "
        "standard error; default 1,048,576)",
    )
    variance.add_argument(
        "--max-steps",
        type=_options.positive_int,
        default=128,
        metavar="T",
        help="tabular: episode length cap (default 128)",
    )


def _add_output_options(variance: argparse.ArgumentParser) -> None:
    variance.add_argument(
        "--quiet",
        action="store_true",
        help="no progress lines (by default one per estimator and size, "
        "or per checkpoint, on stderr)",
    )
    variance.add_argument(
        "--json",
        type=pathlib.Path,
        metavar="PATH",
        help="write every figure of the table, per estimator, as JSON",
    )
    variance.add_argument(
        "--plot",
        type=pathlib.Path,
        metavar="PATH",
        help="write a PNG (PATH ends in .png, or .png is added): variance per estimator, "
        "cosine vs sample size (with --along-training: cosine, SNR and variance vs updates)",
    )
    variance.add_argument(
        "--out",
        type=pathlib.Path,
        metavar="DIR",
        help="write both, as DIR/variance.json and DIR/variance.png "
        "(variance_along_training.* with --along-training); no other pgjax "
        "process may write into DIR meanwhile",
    )


# ------------------------------------------------------------------- the request


@dataclasses.dataclass(frozen=True)
class Outputs:
    """Where a study's figures go, each checked writable before any work."""

    json: pathlib.Path | None = None
    plot: pathlib.Path | None = None  # always a .png
    folder: pathlib.Path | None = None  # --out DIR, held against other processes


@dataclasses.dataclass(frozen=True)
class PointStudy:
    """Estimators at one policy: a tabular world's (against its exact gradient) or a
    gymnax env's (against a large-sample mean of the first estimator)."""

    env: str
    problem: tabular.TabularProblem | sampled.SampledProblem
    chosen: Mapping[str, Callable | Family]
    theta_name: str  # "0", "random" or "init"; unused with a saved policy
    saved: SavedPolicy | None
    checkpoint: pathlib.Path | None
    sizes: list[int]
    repeats: int
    reference_samples: int
    seed: int
    quiet: bool
    outputs: Outputs
    behaviour: tabular.BehaviourSetup | None = None  # tabular --behaviour: θ, μ, the gap
    behaviour_name: str = ""  # --behaviour FORM or --behaviour-checkpoint FILE
    reference_family: Family | None = None  # the reference's, where not `chosen`'s


@dataclasses.dataclass(frozen=True)
class PathwiseStudy:
    """The pathwise estimators over horizons H and numbers of trajectories n."""

    env: str
    problem: pathwise.ContinuousProblem
    chosen: list[str]
    exact: bool  # LQG at --theta: the exact gradient is the reference
    saved: SavedPolicy | None
    checkpoint: pathlib.Path | None
    theta_name: str
    horizons: list[int]
    sizes: list[int]
    repeats: int
    reference_samples: int
    reference_estimator: str
    seed: int
    quiet: bool
    outputs: Outputs


@dataclasses.dataclass(frozen=True)
class AlongTrainingStudy:
    """The score-function family at every checkpoint of a run."""

    env: str
    checkpoint: pathlib.Path
    chosen: list[str]
    sizes: list[int]
    repeats: int
    reference_repeats: int
    reference_samples: int  # in all: reference_repeats whole repeats
    rollout_steps: int
    seed: int
    quiet: bool
    outputs: Outputs


@dataclasses.dataclass(frozen=True)
class SequenceStudy:
    """The group estimators on a sequence world, by their exact moments."""

    world: SequenceWorld
    world_name: str
    theta_name: str  # "0" or "random"
    seed: int
    chosen: list[str]
    group_sizes: list[int]
    budget: int
    quiet: bool
    outputs: Outputs


Study = PointStudy | PathwiseStudy | AlongTrainingStudy | SequenceStudy


def request(parser: _options.Parser, args: argparse.Namespace) -> Study:
    """The one validated study of this command line: every option checked against the
    env, the policy and each other, outputs last; a usage error (one line) otherwise."""
    import pgjax

    if args.env == SEQUENCE_ENV:
        return _sequence_request(parser, args)
    given = [option for option in SEQUENCE_ONLY if getattr(args, option[2:].replace("-", "_"))]
    if given:
        parser.error(f"{given[0]} is for {SEQUENCE_ENV}, not {args.env}")
    try:
        env, env_params = pgjax.envs.make(args.env)
    except pgjax.envs.EnvUnavailableError as error:  # not the command line's fault
        parser.fault(str(error))
    except (ValueError, TypeError) as error:
        parser.error(f"ENV {error}")
    if args.behaviour is not None and not hasattr(env, "tabular"):
        parser.error(
            "--behaviour is for pgjax's tabular worlds; on gymnax envs give "
            "--behaviour-checkpoint FILE with --checkpoint FILE"
        )
    if args.behaviour_checkpoint is not None and args.along_training:
        parser.error("--behaviour-checkpoint compares two checkpoints; drop --along-training")
    if _continuous_mode(parser, args, env, env_params):
        return _pathwise_request(parser, args)
    if hasattr(env, "tabular"):
        return _tabular_request(parser, args)
    if args.episodes:
        parser.error("--episodes is for pgjax's tabular worlds; use --samples here")
    if args.theta == "random":
        parser.error(
            "--theta random is for tabular worlds; on gymnax envs the default, "
            "init, is a random initialisation of the network"
        )
    if args.along_training:
        return _along_training_request(parser, args)
    return _gymnax_request(parser, args)


SEQUENCE_ENV = "SequenceWorld"
SEQUENCE_ONLY = ("--world", "--group-sizes", "--budget")
# what a sequence study has no use for: it samples nothing, and has no episodes or runs
NOT_FOR_SEQUENCES = (
    "--episodes",
    "--samples",
    "--horizon",
    "--rollout-steps",
    "--repeats",
    "--checkpoint",
    "--along-training",
    "--behaviour",
    "--behaviour-checkpoint",
    "--reference-estimator",
)


def _sequence_request(parser, args) -> SequenceStudy:
    """SequenceWorld: the world, θ, the estimators and sizes checked, outputs last."""
    import jax

    from pgjax import exact
    from pgjax.variance import sequences

    given = [
        o for o in NOT_FOR_SEQUENCES if getattr(args, o[2:].replace("-", "_")) not in (None, False)
    ]
    if given:
        parser.error(
            f"{given[0]} is not for {SEQUENCE_ENV}: its estimators' moments are exact "
            "(nothing is sampled); use --group-sizes, --budget, --theta and --world"
        )
    if args.theta == "init":
        parser.error(f"--theta init is for gymnax networks; on {SEQUENCE_ENV} use 0 or random")
    try:
        chosen = sequences.check_estimators(args.estimators)
    except ValueError as error:
        parser.error(f"--estimators: {error}")
    group_sizes = args.group_sizes or list(SEQUENCE_GROUP_SIZES)
    budget = args.budget or SEQUENCE_BUDGET
    try:
        sequences.check_group_sizes(group_sizes, budget)
    except ValueError as error:
        parser.error(f"--group-sizes {','.join(map(str, group_sizes))}, --budget {budget}: {error}")
    world_name = args.world or "easy_hard"
    if world_name == "easy_hard":
        world = exact.easy_hard_sequence_world()
    else:
        world = exact.random_sequence_world(
            jax.random.key(args.seed), num_prompts=2, vocab_size=3, max_length=3
        )
    return SequenceStudy(
        world=world,
        world_name=world_name,
        theta_name=args.theta or "0",
        seed=args.seed,
        chosen=chosen,
        group_sizes=group_sizes,
        budget=budget,
        quiet=args.quiet,
        outputs=_outputs(parser, args),
    )


def _outputs(parser, args, stem: str = "variance") -> Outputs:
    """--out, --json and --plot made writable before any work; the figure a .png."""
    json, plot = args.json, args.plot
    if args.out is not None:
        _options.output_dir(parser, "--out", args.out)
        json = json or args.out / f"{stem}.json"
        plot = plot or args.out / f"{stem}.png"
    if json is not None:
        _options.output_file(parser, "--json", json)
    if plot is not None:
        plot = _png(parser, plot)
        _options.output_file(parser, "--plot", plot)
    return Outputs(json, plot, args.out)


def _png(parser, path: pathlib.Path) -> pathlib.Path:
    """--plot PATH as the PNG file it writes: PATH.png where PATH has no suffix (as
    matplotlib would name it); another suffix is refused before any work."""
    if path.is_dir():
        return path  # output_file names the problem
    if not path.suffix:
        return path.with_suffix(".png")
    if path.suffix.lower() != ".png":
        parser.error(
            f"--plot {path}: the figure is a PNG; give a name ending in .png (or no "
            f"suffix, and .png is added), not {path.suffix}"
        )
    return path


def _tabular_request(parser, args) -> PointStudy:
    from pgjax.variance import tabular

    if args.samples or args.checkpoint or args.rollout_steps or args.along_training:
        parser.error(
            "--samples, --rollout-steps, --checkpoint and --along-training are "
            "for gymnax environments; on tabular worlds use --episodes and "
            "--theta"
        )
    if args.theta == "init":
        parser.error("--theta init is for gymnax networks; on tabular worlds use 0 or random")
    if args.behaviour_checkpoint is not None:
        parser.error("--behaviour-checkpoint is for gymnax envs; on tabular worlds use --behaviour")
    problem = tabular.tabular_problem(args.env, max_steps=args.max_steps)
    theta_name = args.theta or "0"
    behaviour = args.behaviour or tabular.Behaviour("uniform")
    default = TABULAR_DEFAULT if args.behaviour is None else TABULAR_OFF_POLICY_DEFAULT
    names = args.estimators or default
    if args.behaviour is not None and not set(names) & set(tabular.OFF_POLICY):
        parser.error(
            f"--behaviour {args.behaviour}: no off-policy estimator chosen; choose from "
            + ", ".join(tabular.OFF_POLICY)
        )
    try:
        setup = tabular.behaviour_policy(
            problem, _tabular_theta(problem, theta_name, args.seed), behaviour
        )
    except ValueError as error:
        parser.error(f"--behaviour {error}")
    try:
        chosen = tabular.estimators(problem, names, behavior=setup.behavior)
    except ValueError as error:
        parser.error(f"--estimators: {error}")
    return PointStudy(
        env=args.env,
        problem=problem,
        chosen=chosen,
        theta_name=theta_name,
        saved=None,
        checkpoint=None,
        sizes=args.episodes or [10, 100, 1000],
        repeats=args.repeats or 1000,
        reference_samples=args.reference_samples,
        seed=args.seed,
        quiet=args.quiet,
        outputs=_outputs(parser, args),
        behaviour=setup if args.behaviour is not None else None,
        behaviour_name=str(behaviour),
    )


def _tabular_theta(problem, theta_name: str, seed: int):
    """θ of --theta on a tabular world: zeros, or normal with σ 0.5 from --seed."""
    import jax
    import jax.numpy as jnp

    if theta_name == "0":
        return jnp.zeros(problem.num_parameters)
    return 0.5 * jax.random.normal(jax.random.key(seed), (problem.num_parameters,))


def _gymnax_request(parser, args) -> PointStudy:
    from pgjax.runs import store
    from pgjax.variance import sampled

    if args.checkpoint is not None and args.theta is not None:
        parser.error("give the policy once: --checkpoint or --theta")
    saved = (
        None if args.checkpoint is None else _saved(parser, args.checkpoint, args.env, store.load)
    )
    if args.behaviour_checkpoint is not None:
        return _off_policy_request(parser, args, saved)
    problem, names = _gymnax_problem(parser, args, saved)
    return _gymnax_study(
        parser,
        args,
        problem,
        sampled.estimators(problem, names),
        saved,
        theta_name=args.theta or "init",
    )


def _gymnax_study(
    parser, args, problem: sampled.SampledProblem, chosen, saved, **extra
) -> PointStudy:
    """The study of `chosen` on a gymnax env, its sizes checked against the rollouts."""
    sizes = args.samples or GYMNAX_SIZES
    _check_sizes(parser, problem, sizes, args.reference_samples)
    return PointStudy(
        env=args.env,
        problem=problem,
        chosen=chosen,
        saved=saved,
        checkpoint=args.checkpoint,
        sizes=sizes,
        repeats=args.repeats or 64,
        reference_samples=args.reference_samples,
        seed=args.seed,
        quiet=args.quiet,
        outputs=_outputs(parser, args),
        **extra,
    )


def _off_policy_request(
    parser: _options.Parser, args: argparse.Namespace, target: SavedPolicy | None
) -> PointStudy:
    """--checkpoint B --behaviour-checkpoint A: the off-policy estimators of B's gradient
    from A's rollouts; both checked (readable, same env, same network) before any work."""
    import jax

    from pgjax.runs import store
    from pgjax.variance import sampled

    option = f"--behaviour-checkpoint {args.behaviour_checkpoint}"
    if target is None:
        parser.error(f"{option}: give the target policy too, --checkpoint FILE")
    try:
        behaviour = store.load(args.behaviour_checkpoint)
    except store.RunError as error:
        parser.error(f"--behaviour-checkpoint {error}")
    if behaviour.spec.env != args.env:
        parser.error(f"{option}: the run trained on {behaviour.spec.env}, not {args.env}")
    steps = args.rollout_steps or ROLLOUT_STEPS
    problem = sampled.from_saved(target, rollout_steps=steps)
    target_params, behaviour_params = target.params_of_seed(0), behaviour.params_of_seed(0)
    shapes = [jax.tree.map(lambda leaf: leaf.shape, p) for p in (target_params, behaviour_params)]
    if behaviour.policy.module != target.policy.module or shapes[0] != shapes[1]:
        parser.error(
            f"{option}: its network differs from --checkpoint's ({behaviour.spec.algo} "
            f"and {target.spec.algo}); give two checkpoints of one run"
        )
    try:
        chosen = sampled.off_policy_estimators(problem, behaviour_params, args.estimators)
    except ValueError as error:
        parser.error(f"--estimators: {error}" if problem.has_critic else f"--checkpoint {error}")
    return _gymnax_study(
        parser,
        args,
        problem,
        chosen,
        target,
        theta_name="init",
        behaviour_name=f"checkpoint {args.behaviour_checkpoint}",
        reference_family=sampled.estimators(problem, [sampled.OFF_POLICY_REFERENCE])["sampled"],
    )


def _saved(parser, path: pathlib.Path, env_name: str, load):
    """A saved policy (`load(path)`), refused with one line if unreadable or of another env."""
    from pgjax.runs import store

    try:
        saved = load(path)
    except store.RunError as error:
        parser.error(f"--checkpoint {error}")
    if saved.spec.env != env_name:
        parser.error(f"--checkpoint {path}: the run trained on {saved.spec.env}, not {env_name}")
    return saved


def _gymnax_problem(
    parser: _options.Parser, args: argparse.Namespace, saved: SavedPolicy | None
) -> tuple[sampled.SampledProblem, list[str]]:
    """The problem and the chosen estimators' names, every option checked."""
    from pgjax.variance import sampled

    steps = args.rollout_steps or ROLLOUT_STEPS
    if saved is None:
        problem = sampled.sampled_problem(args.env, rollout_steps=steps)
    else:
        problem = sampled.from_saved(saved, rollout_steps=steps)
    default = sampled.STUDY if args.along_training and problem.has_critic else None
    try:
        chosen = sampled.check_estimators(problem, args.estimators or default)
    except ValueError as error:
        if saved is not None and not problem.has_critic:
            parser.error(
                f"--checkpoint {args.checkpoint}: the {saved.spec.algo} policy has no "
                f"critic; --estimators: {error}"
            )
        parser.error(f"--estimators: {error}")
    return problem, chosen


def _check_sizes(parser, problem, sizes, reference_samples) -> None:
    from pgjax.variance import sampled

    bad = sampled.bad_sizes(problem, sizes)
    if bad:
        parser.error(
            f"--samples must be multiples of --rollout-steps {problem.rollout_steps}, got {bad}"
        )
    if reference_samples < 2 * problem.rollout_steps:
        parser.error(
            f"--reference-samples must be at least 2 rollouts of --rollout-steps "
            f"{problem.rollout_steps} (for its standard error), got "
            f"{reference_samples}"
        )


def _along_training_request(parser, args) -> AlongTrainingStudy:
    from pgjax.runs import store

    if args.checkpoint is None:
        parser.error(
            "--along-training needs --checkpoint DIR, the --out folder of a pgjax "
            "train run with --checkpoint-every K"
        )
    if args.theta is not None:
        parser.error("--along-training studies the checkpoints of --checkpoint DIR; drop --theta")
    if not args.checkpoint.is_dir():
        parser.error(
            f"--checkpoint {args.checkpoint}: --along-training needs a run folder, not a file"
        )
    saved_list = store.checkpoints(args.checkpoint)
    if not saved_list:
        parser.error(
            f"--checkpoint {args.checkpoint}: no checkpoints to study along "
            "training; train with --checkpoint-every K --keep-checkpoints all"
        )
    first = _saved(
        parser,
        saved_list[0][1],
        args.env,
        lambda path: store.load_checkpoint(args.checkpoint, path),
    )
    problem, chosen = _gymnax_problem(parser, args, first)
    assert problem.rollout_steps is not None  # _gymnax_problem always sets it
    sizes = args.samples or ALONG_SIZES
    _check_sizes(parser, problem, sizes, args.reference_samples)
    ref_repeats = max(2, min(32, args.reference_samples // problem.rollout_steps))
    per_repeat = (
        args.reference_samples // ref_repeats // problem.rollout_steps * problem.rollout_steps
    )
    return AlongTrainingStudy(
        env=args.env,
        checkpoint=args.checkpoint,
        chosen=chosen,
        sizes=sizes,
        repeats=args.repeats or 32,
        reference_repeats=ref_repeats,
        reference_samples=per_repeat * ref_repeats,
        rollout_steps=problem.rollout_steps,
        seed=args.seed,
        quiet=args.quiet,
        outputs=_outputs(parser, args, "variance_along_training"),
    )


CONTINUOUS_ONLY = "LQG, Pendulum-v1, MountainCarContinuous-v0"
PATHWISE_SUGGESTION = (
    "a larger --reference-samples shrinks the reference's standard error "
    "(as 1/√N); or compare at another point: --theta, or --checkpoint DIR "
    "of a pgjax train run"
)
UNBIASED_REFERENCES = ("pathwise", "score_function", "score_function_baseline")


def _continuous_mode(parser, args, env, env_params) -> bool:
    """Whether this command line compares the pathwise estimators: on a continuous-action
    env with --horizon, with --estimators naming them, or on LQG unless --estimators names
    only others. Refuses --horizon, --reference-estimator and the pathwise names where
    they cannot apply, and a mixture of both families' names."""
    from pgjax.envs import LQG
    from pgjax.variance import pathwise

    given = args.estimators or []
    ours = [name for name in given if pathwise.is_name(name)]
    continuous = not hasattr(env, "tabular") and not isinstance(
        env.action_space(env_params), _discrete_space()
    )
    if not continuous:
        if args.horizon or args.reference_estimator or ours:
            what = (
                "--horizon"
                if args.horizon
                else "--reference-estimator"
                if args.reference_estimator
                else f"--estimators {';'.join(ours)}"
            )
            parser.error(
                f"{what}: the pathwise estimators need a differentiable "
                f"continuous-action env ({CONTINUOUS_ONLY}), not {args.env}"
            )
        return False
    mode = bool(args.horizon or ours or (isinstance(env, LQG) and not given))
    if not mode:
        if args.reference_estimator:
            parser.error("--reference-estimator is for the pathwise estimators (give --horizon H)")
        return False
    others = [name for name in given if name not in ours]
    if others:
        parser.error(
            f"--estimators: {others} are not pathwise estimators; with --horizon "
            f"(or on LQG) choose from {', '.join(pathwise.names())}"
        )
    return True


def _discrete_space():
    from gymnax.environments import spaces

    return spaces.Discrete


def _pathwise_request(parser, args) -> PathwiseStudy:
    """The pathwise study, its family-specific options checked, then its sizes."""
    from pgjax.runs import store
    from pgjax.variance import pathwise

    exact = _check_pathwise_options(parser, args)
    try:
        chosen = pathwise.check_names(args.estimators)
    except ValueError as error:
        parser.error(f"--estimators: {error}")
    if args.reference_estimator is not None:
        _check_reference_estimator(parser, args.reference_estimator, exact)
    saved = None
    if args.checkpoint is not None:
        saved = _saved(parser, args.checkpoint, args.env, store.load)
    try:
        problem = pathwise.from_saved(saved) if saved is not None else pathwise.problem(args.env)
    except ValueError as error:
        parser.error(f"ENV {error}" if saved is None else f"--checkpoint {error}")
    horizons = args.horizon or CONTINUOUS_HORIZONS
    if problem.max_horizon is not None and max(horizons) > problem.max_horizon:
        parser.error(
            f"--horizon must be at most {args.env}'s episode length "
            f"{problem.max_horizon}, got {max(horizons)}"
        )
    sizes = args.episodes or CONTINUOUS_EPISODES
    least = pathwise.minimum_samples(chosen)
    if min(sizes) < least:
        parser.error(
            f"--episodes must be at least {least} for inverse_variance_mixture "
            f"(its weight is a variance of the trajectories), got {min(sizes)}"
        )
    return PathwiseStudy(
        env=args.env,
        problem=problem,
        chosen=chosen,
        exact=exact,
        saved=saved,
        checkpoint=args.checkpoint,
        theta_name=args.theta or ("0" if exact else "init"),
        horizons=horizons,
        sizes=sizes,
        repeats=args.repeats or 64,
        reference_samples=args.reference_samples,
        reference_estimator=args.reference_estimator or pathwise.REFERENCE_ESTIMATOR,
        seed=args.seed,
        quiet=args.quiet,
        outputs=_outputs(parser, args),
    )


def _check_pathwise_options(parser, args) -> bool:
    """The options of the other families refused, --theta checked; whether the reference
    is LQG's exact gradient."""
    for option, value in (
        ("--samples", args.samples),
        ("--rollout-steps", args.rollout_steps),
        ("--along-training", args.along_training),
        ("--behaviour-checkpoint", args.behaviour_checkpoint),
    ):
        if value:
            parser.error(
                f"{option} is for the score-function family on gymnax envs; the "
                "pathwise estimators take --episodes (trajectories per estimate) "
                "and --horizon"
            )
    exact = args.env == "LQG" and args.checkpoint is None
    if args.checkpoint is not None and args.theta is not None:
        parser.error("give the policy once: --checkpoint or --theta")
    allowed = ("0", "random") if exact else ("init", "0")
    if args.theta is not None and args.theta not in allowed:
        parser.error(
            f"--theta {args.theta}: on {args.env} with the pathwise estimators use "
            f"{' or '.join(allowed)}"
        )
    return exact


def _check_reference_estimator(parser, name: str, exact: bool) -> None:
    from pgjax.variance import pathwise

    if exact:
        parser.error("--reference-estimator: LQG's reference is the exact gradient")
    try:
        pathwise.check_names([name])
    except ValueError as error:
        parser.error(f"--reference-estimator: {error}")
    if name not in UNBIASED_REFERENCES:
        parser.error(
            f"--reference-estimator: {name} is biased or "
            "has a sample-dependent weight; choose pathwise, score_function or "
            "score_function_baseline"
        )


# ------------------------------------------------------------------- the steps


def run(parser: _options.Parser, args: argparse.Namespace) -> int:
    """The request, then its steps: hold the outputs, estimate, print, write."""

    def work() -> int:
        study = request(parser, args)
        prepare_outputs(parser, study.outputs)
        if isinstance(study, PathwiseStudy):
            return _run_pathwise(parser, study)
        if isinstance(study, AlongTrainingStudy):
            return _run_along_training(parser, study)
        if isinstance(study, SequenceStudy):
            return _run_sequences(parser, study)
        return _run_point(parser, study)

    return _signals.stops_cleanly("pgjax variance", work, "nothing more was written")


def prepare_outputs(parser: _options.Parser, outputs: Outputs) -> None:
    """--out DIR held by this process until the command ends (no other pgjax process
    writes into it meanwhile); the files were made writable by the request."""
    if outputs.folder is not None:
        _options.hold_output_dir(parser, "--out", outputs.folder)


def _progress(total: int, start: float, describe: Callable[..., str]) -> Callable:
    """``on_progress(*what)``: ``DESCRIBE(*what): done (k/TOTAL, s)`` on stderr."""
    done = iter(range(1, total + 1))

    def report(*what) -> None:
        print(
            f"{describe(*what)}: done ({next(done)}/{total}, {time.perf_counter() - start:.1f} s)",
            file=sys.stderr,
            flush=True,
        )

    return report


def _write(parser, outputs: Outputs, json_text: Callable[[], str], plot: Callable) -> None:
    """The JSON (`json_text()`) and the figure (``plot(path)``) where asked; a fault
    (one line, exit status 1) if one cannot be written."""
    from pgjax import output

    try:
        if outputs.json is not None:
            output.write_text(outputs.json, json_text())
            print(f"wrote {outputs.json}")
        if outputs.plot is not None:
            plot(outputs.plot)
            print(f"wrote {outputs.plot}")
    except OSError as error:
        parser.fault(f"cannot write {error.filename}: {error.strerror}")


def _point_reference(study: PointStudy, key) -> tuple:
    """``(θ, g*, what g* is, degenerate)``: θ from --theta or the saved policy; g* exact on
    a tabular world, else the mean of --reference-samples of the first estimator."""
    import jax
    import jax.numpy as jnp

    from pgjax import variance
    from pgjax.variance import sampled, tabular

    problem = study.problem
    if isinstance(problem, tabular.TabularProblem):
        if study.behaviour is not None:
            theta = study.behaviour.theta
        else:
            theta = _tabular_theta(problem, study.theta_name, study.seed)
        return theta, tabular.exact_gradient(problem, theta), "exact ∇J₁", None
    if study.saved is not None:
        theta = study.saved.params_of_seed(0)
    else:
        theta = sampled.init_params(problem, key)
        if study.theta_name == "0":
            theta = jax.tree.map(jnp.zeros_like, theta)
    family = study.reference_family or study.chosen["sampled"]
    assert isinstance(family, variance.Family)  # for mypy: sampled.estimators' one
    first = family.names[0]
    per_repeat, ref_repeats = sampled.reference_shape(problem, study.reference_samples)
    ref = sampled.reference(
        family, theta, num_samples=per_repeat, repeats=ref_repeats, key=jax.random.fold_in(key, 1)
    )
    kind = f"mean of {ref.total_samples:,} samples of {first} ({ref_repeats} repeats)"
    degenerate = sampled.degeneracy(ref, first, sampled.policy_parameters(problem, theta))
    return theta, jnp.asarray(ref.mean[first], jnp.float32), kind, degenerate


def _run_point(parser, study: PointStudy) -> int:
    """Estimate at one point, print the table, write the JSON and the figure."""
    import jax

    from pgjax import variance
    from pgjax.variance import report

    key = jax.random.key(study.seed)
    start = time.perf_counter()
    theta, reference, reference_kind, degenerate = _point_reference(study, key)
    results = variance.compare(
        study.chosen,
        theta,
        num_samples=study.sizes,
        repeats=study.repeats,
        key=jax.random.fold_in(key, 2),
        reference=reference,
        on_progress=None
        if study.quiet
        else _progress(len(study.chosen) * len(study.sizes), start, "{} at n = {:,}".format),
    )
    wall = time.perf_counter() - start
    point = f"checkpoint {study.checkpoint}" if study.checkpoint else f"θ = {study.theta_name}"
    if study.behaviour_name.startswith("lag:"):
        point += f" + {study.behaviour_name[4:]} exact-gradient updates"
    print(
        f"{study.env}, {point}, reference: {reference_kind}; {study.repeats} repeats "
        f"per estimator and size, {wall:.1f} s"
    )
    behaviour_line = _behaviour_line(study)
    if behaviour_line:
        print(behaviour_line)
    print(report.table(results, degenerate=degenerate))
    if degenerate:
        print(f"{point} is a degenerate point; {SUGGESTION}")
    _write(
        parser,
        study.outputs,
        lambda: _point_json(study, results, point, reference_kind, reference, degenerate, wall),
        lambda path: report.plot(
            results,
            path,
            title=f"{study.env}: gradient estimators at {point} ({reference_kind})"
            + (" — DEGENERATE POINT" if degenerate else ""),
        ),
    )
    return 0


def _behaviour_line(study: PointStudy) -> str:
    """What acted, for a study with --behaviour or --behaviour-checkpoint ("" without)."""
    if study.behaviour_name.startswith("checkpoint "):
        return (
            f"behaviour: the policy of {study.behaviour_name}; the target's critic in "
            "V-trace and at the cuts"
        )
    if study.behaviour is None:
        return ""
    gap = study.behaviour.gap
    if study.behaviour_name.startswith("lag:"):
        what = (
            f"π of θ = {study.theta_name}, the target {study.behaviour_name[4:]} "
            "exact-gradient updates later"
        )
    else:
        what = "uniform" if study.behaviour_name == "uniform" else "(1 − ε)π + ε·uniform"
    return (
        f"behaviour {study.behaviour_name}: μ = {what}; policy gap: mean TV "
        f"{gap['mean_tv']:.4g}, mean KL(π‖μ) {gap['mean_kl']:.4g}, max π/μ {gap['max_ratio']:.4g}"
    )


def _point_json(study, results, point, reference_kind, reference, degenerate, wall) -> str:
    import jax.flatten_util
    import numpy as np

    from pgjax.variance import report, tabular

    context = (
        {}
        if isinstance(study.problem, tabular.TabularProblem)
        else {"degenerate": degenerate, "suggestion": SUGGESTION if degenerate else None}
    )
    if study.behaviour is not None:
        context.update(behaviour=study.behaviour_name, policy_gap=study.behaviour.gap)
    elif study.behaviour_name.startswith("checkpoint "):
        context.update(behaviour=study.behaviour_name)
    return report.to_json(
        results,
        env=study.env,
        theta=point,
        reference=reference_kind,
        reference_gradient=np.asarray(jax.flatten_util.ravel_pytree(reference)[0]).tolist(),
        repeats=study.repeats,
        wall_time_s=wall,
        **context,
    )


def _pathwise_estimates(study: PathwiseStudy) -> tuple[dict, str, float]:
    """``(pathwise.study's dict, the point's name, wall time)`` at θ of --theta or the
    saved policy."""
    import jax

    from pgjax.variance import pathwise

    key = jax.random.key(study.seed)
    if study.saved is not None:
        theta, point = study.saved.params_of_seed(0), f"checkpoint {study.checkpoint}"
    else:
        theta = pathwise.init_params(study.problem, key, study.theta_name)
        point = f"θ = {study.theta_name}"
    start = time.perf_counter()
    total = len(study.horizons) * len(study.sizes)
    results = pathwise.study(
        study.problem,
        theta,
        horizons=study.horizons,
        num_samples=study.sizes,
        repeats=study.repeats,
        key=key,
        chosen=study.chosen,
        reference_steps=study.reference_samples,
        reference_estimator=study.reference_estimator,
        on_progress=None
        if study.quiet
        else _progress(total, start, lambda horizon, name, n: f"H = {horizon}, n = {n:,}"),
    )
    return results, point, time.perf_counter() - start


def _run_pathwise(parser, study: PathwiseStudy) -> int:
    """The pathwise study over horizons, its table per horizon, the JSON and the figure."""
    from pgjax.variance import report

    results, point, wall = _pathwise_estimates(study)
    gamma = study.problem.gamma
    print(
        f"{study.env}, {point}, γ = {gamma:g}: pathwise estimators from n "
        f"trajectories of H steps; {study.repeats} repeats per estimator, H and n, {wall:.1f} s"
    )
    print(report.horizons_table(results))
    degenerate = [h for h in study.horizons if results["references"][h].degenerate]
    if degenerate:
        print(f"{point} is a degenerate point at H = {degenerate}; {PATHWISE_SUGGESTION}")
    _write(
        parser,
        study.outputs,
        lambda: report.horizons_json(
            results,
            env=study.env,
            theta=point,
            gamma=gamma,
            repeats=study.repeats,
            wall_time_s=wall,
        ),
        lambda path: report.plot_horizons(
            results, path, title=f"{study.env}: pathwise and score-function estimators at {point}"
        ),
    )
    return 0


def _run_along_training(parser, study: AlongTrainingStudy) -> int:
    """Every checkpoint of the run, its table, the JSON and the figure."""
    from pgjax.variance import report, training

    def progress(line):
        print(line, file=sys.stderr, flush=True)

    results = training.along_training(
        study.checkpoint,
        estimators=study.chosen,
        sizes=study.sizes,
        repeats=study.repeats,
        reference_samples=study.reference_samples,
        reference_repeats=study.reference_repeats,
        rollout_steps=study.rollout_steps,
        seed=study.seed,
        on_progress=None if study.quiet else progress,
    )
    timing = results["timing"]
    print(
        f"{study.env}, {len(results['checkpoints'])} checkpoints of {study.checkpoint}: "
        f"{timing['total_s']:.1f} s (compile {timing['compile_s']:.1f}, references "
        f"{timing['reference_s']:.1f}, estimates {timing['estimates_s']:.1f}, statistics "
        f"{timing['statistics_s']:.1f})"
    )
    print(report.along_training_table(results))
    if any(record["degenerate"] for record in results["checkpoints"]):
        print(f"some checkpoints are degenerate points; {SUGGESTION}")
    _write(
        parser,
        study.outputs,
        lambda: report.along_training_json(results),
        lambda path: report.plot_along_training(results, path),
    )
    return 0


def _run_sequences(parser, study: SequenceStudy) -> int:
    """The group estimators' exact moments at θ, the table, the JSON and the figure."""
    import jax

    from pgjax.variance import report, sequences

    world = study.world
    shape = (world.num_prompts, world.num_prefixes, world.vocab_size)
    theta = (
        jax.numpy.zeros(shape)
        if study.theta_name == "0"
        else 0.5 * jax.random.normal(jax.random.fold_in(jax.random.key(study.seed), 1), shape)
    )
    start = time.perf_counter()
    total = len(study.chosen) * len(study.group_sizes)
    results = sequences.compare(
        world,
        theta,
        estimators=study.chosen,
        group_sizes=study.group_sizes,
        budget=study.budget,
        on_progress=None
        if study.quiet
        else _progress(total, start, lambda name, g: f"{name} at G = {g}"),
    )
    wall = time.perf_counter() - start
    point = f"θ = {study.theta_name}"
    where = (
        f"{SEQUENCE_ENV} {study.world_name} ({world.num_prompts} prompts, "
        f"V = {world.vocab_size}, L = {world.max_length})"
    )
    print(f"{where}, {point}: group estimators against the exact ∇J, {wall:.1f} s")
    print(report.sequences_table(results))
    _write(
        parser,
        study.outputs,
        lambda: report.sequences_json(
            results, env=SEQUENCE_ENV, world=study.world_name, theta=point, wall_time_s=wall
        ),
        lambda path: report.plot_sequences(
            results, path, title=f"{where}: group estimators at {point}"
        ),
    )
    return 0
