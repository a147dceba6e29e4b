"""The README's drop-in recipes ("Drop-in recipes: TRL, verl and Tunix GRPO") against
plain-numpy transcriptions of each codebase's convention, written from reading its code
(the file and function each one follows is named in its docstring), in float64.

Each recipe block of README.md is run as it is written; its loss and its gradient in the
log-probabilities are compared with the transcription's value and its central finite
differences (verl's GSPO-token loss, whose gradient a stop-gradient trick sets, with its
own gradient transcribed). The inputs keep every completion non-empty and every group at
least two, where the README says pgjax and these codebases part."""

from collections import defaultdict

import jax
import numpy as np

from tests.test_readme import BLOCKS

P, G, L = 3, 4, 5  # prompts, completions per prompt, padded completion length
B = P * G


def _recipe(marker):
    (block,) = [b for b in BLOCKS if marker in b]
    namespace = {}
    exec(compile(block, "README.md", "exec"), namespace)
    return namespace


def inputs(seed=0):
    rng = np.random.default_rng(seed)
    rewards = rng.normal(size=B)
    rewards[G : 2 * G] = 1.0  # an all-equal group: no signal
    rewards[2 * G :] = [0.0, 1.0, 1.0, 0.0]  # a verifiable 0/1 reward
    old = -np.abs(rng.normal(size=(B, L))) - 0.5
    log_probs = old + 0.3 * rng.normal(size=(B, L))
    ref = old + 0.2 * rng.normal(size=(B, L))
    lengths = rng.integers(1, L + 1, size=B)  # right-padded, at least one token each
    mask = np.arange(L)[None, :] < lengths[:, None]
    return rewards, log_probs, old, ref, mask


def finite_differences(f, x, h=1e-6):
    grad = np.zeros_like(x)
    for i in np.ndindex(x.shape):
        up, down = x.copy(), x.copy()
        up[i] += h
        down[i] -= h
        grad[i] = (f(up) - f(down)) / (2 * h)
    return grad


def _compare(got, value_fn, log_probs, rtol=1e-10):
    value, grad = got
    np.testing.assert_allclose(value, value_fn(log_probs), rtol=rtol, atol=1e-12)
    np.testing.assert_allclose(grad, finite_differences(value_fn, log_probs), rtol=1e-6, atol=1e-8)


# ------------------------------------------------------------------------------------ TRL


def trl_advantages(rewards, num_generations, scale_rewards):
    """trl/trainer/grpo_trainer.py, _generate_and_score_completions ("sum_then_normalize"):
    the group mean; torch's std (Bessel-corrected) of the group or of the whole batch;
    (r − mean)/(std + 1e-4), or r − mean for scale_rewards="none"."""
    grouped = rewards.reshape(-1, num_generations)
    mean = np.repeat(grouped.mean(axis=1), num_generations)
    if scale_rewards == "batch":
        std = np.full_like(rewards, rewards.std(ddof=1))
    else:
        std = np.repeat(grouped.std(axis=1, ddof=1), num_generations)
    advantages = rewards - mean
    return advantages if scale_rewards == "none" else advantages / (std + 1e-4)


def trl_loss(log_probs, old, ref, advantages, mask, *, loss_type, epsilon, epsilon_high, beta,
             max_completion_length, level):  # fmt: skip
    """trl/trainer/grpo_trainer.py, _compute_loss: token or sequence importance weights,
    −min(c₁A, clip(c₁)A) per token, + β·(e^(ref−lp) − (ref − lp) − 1), then the loss
    type's normalisation (dapo: the batch's token count, one process)."""
    log_ratio = log_probs - old
    if level == "sequence":
        log_ratio = ((log_ratio * mask).sum(-1) / np.maximum(mask.sum(-1), 1.0))[:, None]
    coef_1 = np.exp(log_ratio)
    coef_2 = np.clip(coef_1, 1 - epsilon, 1 + epsilon_high)
    adv = advantages[:, None]
    per_token_loss = -np.minimum(coef_1 * adv, coef_2 * adv)
    if beta:
        per_token_loss = per_token_loss + beta * (np.exp(ref - log_probs) - (ref - log_probs) - 1)
    m = mask.astype(float)
    if loss_type == "grpo":
        return ((per_token_loss * m).sum(-1) / np.maximum(m.sum(-1), 1.0)).mean()
    if loss_type in ("bnpo", "dapo"):
        return (per_token_loss * m).sum() / max(m.sum(), 1.0)
    return (per_token_loss * m).sum() / (per_token_loss.shape[0] * max_completion_length)


TRL_CASES = {  # name → GRPOConfig options the recipe and the transcription take
    "defaults": {},
    "grpo": {"loss_type": "grpo"},
    "bnpo": {"loss_type": "bnpo"},
    "dr_grpo": {"loss_type": "dr_grpo", "max_completion_length": 8, "scale_rewards": "none"},
    "batch_std": {"scale_rewards": "batch"},
    "clip_higher_and_kl": {"epsilon_high": 0.28, "beta": 0.04},
    "grpo_kl": {"loss_type": "grpo", "beta": 0.04},
    "gspo": {"loss_type": "grpo", "importance_sampling_level": "sequence", "epsilon": 3e-2},
}


def _trl_options(options):
    defaults = dict(
        loss_type="dapo", scale_rewards="group", epsilon=0.2, epsilon_high=None, beta=0.0,
        max_completion_length=512, importance_sampling_level="token",
    )  # fmt: skip
    return {**defaults, **options}


def test_trl_recipes_match_a_numpy_transcription_of_trl():
    rewards, log_probs, old, ref, mask = inputs(1)
    recipe = _recipe("def trl_grpo_loss")["trl_grpo_loss"]
    with jax.enable_x64(True):
        got = jax.jit(
            lambda lp: {
                name: jax.value_and_grad(
                    lambda lp, o=options: recipe(
                        rewards, lp, old, mask, num_generations=G, ref_log_probs=ref, **o
                    )
                )(lp)
                for name, options in TRL_CASES.items()
            }
        )(log_probs)
    for name, options in TRL_CASES.items():
        o = _trl_options(options)
        advantages = trl_advantages(rewards, G, o["scale_rewards"])

        def value(lp, o=o, advantages=advantages):
            return trl_loss(
                lp, old, ref, advantages, mask, loss_type=o["loss_type"], epsilon=o["epsilon"],
                epsilon_high=o["epsilon_high"] or o["epsilon"], beta=o["beta"],
                max_completion_length=o["max_completion_length"],
                level=o["importance_sampling_level"],
            )  # fmt: skip

        _compare(got[name], value, log_probs)


# ----------------------------------------------------------------------------------- verl


def verl_grpo_advantages(scores, index, norm_adv_by_std_in_grpo, epsilon=1e-6):
    """verl/trainer/ppo/core_algos.py, compute_grpo_outcome_advantage: scores grouped by
    uid; a group's mean and torch.std (Bessel); (s − mean)/(std + ε) or s − mean."""
    by_uid = defaultdict(list)
    for score, uid in zip(scores, index, strict=True):
        by_uid[uid].append(score)
    out = np.empty_like(scores)
    for i, uid in enumerate(index):
        group = np.array(by_uid[uid])
        deviation = scores[i] - group.mean()
        out[i] = deviation / (group.std(ddof=1) + epsilon) if norm_adv_by_std_in_grpo else deviation
    return out


def verl_rloo_advantages(scores, index):
    """compute_rloo_outcome_advantage: s·n/(n − 1) − mean·n/(n − 1) within the uid's n."""
    by_uid = defaultdict(list)
    for score, uid in zip(scores, index, strict=True):
        by_uid[uid].append(score)
    out = np.empty_like(scores)
    for i, uid in enumerate(index):
        n = len(by_uid[uid])
        out[i] = scores[i] * n / (n - 1) - np.mean(by_uid[uid]) * n / (n - 1)
    return out


def verl_agg_loss(loss_mat, loss_mask, loss_agg_mode):
    """core_algos.agg_loss on one micro-batch (no global batch info, dp_size 1)."""
    m = loss_mask.astype(float)
    if loss_agg_mode == "token-mean":
        return (loss_mat * m).sum() / m.sum()
    seq_tokens = m.sum(-1)
    seq_mask = (seq_tokens > 0).astype(float)  # fully masked sequences left out
    if loss_agg_mode == "seq-mean-token-sum":
        return ((loss_mat * m).sum(-1) * seq_mask).sum() / seq_mask.sum()
    if loss_agg_mode == "seq-mean-token-mean":
        seq_losses = (loss_mat * m).sum(-1) / (seq_tokens + 1e-8)
        return (seq_losses * seq_mask).sum() / seq_mask.sum()
    return (loss_mat * m).sum() / loss_mask.shape[-1]  # seq-mean-token-sum-norm


def verl_vanilla(old, log_prob, advantages, mask, mode, low, high, clip_ratio_c):
    """compute_policy_loss_vanilla: log ratio clamped to [−20, 20], the clipped loss
    max(−Ar, −A clip(r)), and for A < 0 min(that, −A·c)."""
    ratio = np.exp(np.clip(log_prob - old, -20.0, 20.0))
    adv = advantages[:, None]
    clipped = np.maximum(-adv * ratio, -adv * np.clip(ratio, 1 - low, 1 + high))
    dual = np.minimum(-adv * clip_ratio_c, clipped)
    return verl_agg_loss(np.where(adv < 0, dual, clipped), mask, mode)


def verl_gspo(old, log_prob, advantages, mask, low, high):
    """compute_policy_loss_gspo: the value (every token's ratio is its sequence's
    s = exp(mean log ratio), clamped at e^10) and the gradient its stop-gradient trick
    gives, sᵢ,ₜ = sg(sᵢ)·π(yₜ)/sg(π(yₜ)): d sᵢ,ₜ / d log π(yₜ) = sᵢ, aggregated as
    seq-mean-token-mean."""
    lengths = np.maximum(mask.sum(-1), 1)
    s = np.exp(np.minimum(((log_prob - old) * mask).sum(-1) / lengths, 10.0))[:, None]
    adv = advantages[:, None]
    unclipped, clipped = -adv * s, -adv * np.clip(s, 1 - low, 1 + high)
    per_token = np.broadcast_to(np.maximum(unclipped, clipped), mask.shape)
    value = verl_agg_loss(per_token, mask, "seq-mean-token-mean")
    inside = np.abs(np.clip(s, 1 - low, 1 + high) - s) == 0
    slope = np.where((unclipped > clipped) | inside, -adv * s, 0.0)  # d loss / d log π(yₜ)
    weights = mask / (mask.sum(-1, keepdims=True) + 1e-8) / (mask.sum(-1) > 0).sum()
    return value, weights * slope


VERL_LOSS_CASES = {  # name → verl_policy_loss options
    "defaults": {},
    "seq-mean-token-mean": {"loss_agg_mode": "seq-mean-token-mean"},
    "seq-mean-token-sum": {"loss_agg_mode": "seq-mean-token-sum"},
    "seq-mean-token-sum-norm": {"loss_agg_mode": "seq-mean-token-sum-norm"},
    "clip_higher": {"clip_ratio_low": 0.2, "clip_ratio_high": 0.28, "clip_ratio_c": 1.5},
}


def test_verl_advantages_match_a_numpy_transcription_of_verl():
    rewards, *_ = inputs(2)
    order = np.random.default_rng(3).permutation(B)  # groups interleaved in the batch
    scores = rewards[order]
    index = np.array([f"uid-{k}" for k in np.repeat(np.arange(P), G)])[order]
    advantages = _recipe("def verl_advantages")["verl_advantages"]
    with jax.enable_x64(True):
        for norm in (True, False):
            np.testing.assert_allclose(
                advantages(scores, index, norm_adv_by_std_in_grpo=norm),
                verl_grpo_advantages(scores, index, norm),
                rtol=1e-12, atol=1e-12,
            )  # fmt: skip
        np.testing.assert_allclose(
            advantages(scores, index, adv_estimator="rloo"),
            verl_rloo_advantages(scores, index),
            rtol=1e-12, atol=1e-12,
        )  # fmt: skip


def test_verl_policy_losses_match_a_numpy_transcription_of_verl():
    _, log_probs, old, _, mask = inputs(4)
    advantages = np.random.default_rng(5).normal(size=B)
    loss = _recipe("def verl_advantages")["verl_policy_loss"]
    cases = {**VERL_LOSS_CASES, "gspo": {"loss_mode": "gspo", "clip_ratio": 0.05}}
    with jax.enable_x64(True):
        got = jax.jit(
            lambda lp: {
                name: jax.value_and_grad(lambda lp, o=o: loss(old, lp, advantages, mask, **o))(lp)
                for name, o in cases.items()
            }
        )(log_probs)
    for name, options in VERL_LOSS_CASES.items():
        o = {"loss_agg_mode": "token-mean", "clip_ratio_low": 0.2, "clip_ratio_high": 0.2,
             "clip_ratio_c": 3.0, **options}  # fmt: skip

        def value(lp, o=o):
            return verl_vanilla(
                old, lp, advantages, mask, o["loss_agg_mode"], o["clip_ratio_low"],
                o["clip_ratio_high"], o["clip_ratio_c"],
            )  # fmt: skip

        # verl's seq-mean-token-mean divides by nᵢ + 1e-8: a relative 1e-8/nᵢ from nᵢ
        _compare(got[name], value, log_probs, rtol=1e-8 if "token-mean" in name else 1e-10)
    expected_value, expected_grad = verl_gspo(old, log_probs, advantages, mask, 0.05, 0.05)
    np.testing.assert_allclose(got["gspo"][0], expected_value, rtol=1e-8)
    np.testing.assert_allclose(got["gspo"][1], expected_grad, rtol=1e-8, atol=1e-12)


def test_the_verl_inputs_clip_and_dual_clip():
    _, log_probs, old, _, mask = inputs(4)
    advantages = np.random.default_rng(5).normal(size=B)[:, None]
    r = np.exp(log_probs - old)[np.broadcast_to(mask, log_probs.shape)]
    a = np.broadcast_to(advantages, mask.shape)[mask]
    assert ((r > 1.28) & (a > 0)).any() and ((r < 0.8) & (a < 0)).any()
    assert ((r > 1.5) & (a < 0)).any()  # the clip_higher case's dual clip c = 1.5
    s = np.exp(((log_probs - old) * mask).sum(-1) / mask.sum(-1))
    assert (np.abs(s - 1) > 0.05).any() and (np.abs(s - 1) < 0.05).any()


# ---------------------------------------------------------------------------------- Tunix


def tunix_advantages(rewards, num_generations, estimator):
    """tunix/rl/algo_core.py: compute_advantages ((r − mean)/(std ddof 1 + 1e-6)),
    compute_rloo_advantages (r − (Σ − r)/(G − 1)), compute_drgrpo_advantages (r − mean)."""
    grouped = rewards.reshape(-1, num_generations)
    if estimator == "rloo":
        others = (grouped.sum(-1, keepdims=True) - grouped) / (num_generations - 1)
        return (grouped - others).reshape(-1)
    mean = np.repeat(grouped.mean(-1), num_generations)
    if estimator == "drgrpo":
        return rewards - mean
    return (rewards - mean) / (np.repeat(grouped.std(-1, ddof=1), num_generations) + 1e-6)


def tunix_aggregate(per_token_loss, mask, mode):
    """tunix/rl/common.py, aggregate_loss (unpacked rows): (sum, denominator, min)."""
    m = mask.astype(float)
    seq_tokens = m.sum(-1)
    non_empty = (seq_tokens > 0).sum()
    if mode == "token-mean":
        return (per_token_loss * m).sum(), m.sum(), 1.0
    if mode == "sequence-mean-token-mean":
        seq = (per_token_loss * m).sum(-1) / np.maximum(seq_tokens, 1.0)
        return seq.sum(), non_empty, 1.0
    if mode == "sequence-mean-token-scale":  # its default norm: the padded length
        return ((per_token_loss * m).sum(-1) / mask.shape[-1]).sum(), non_empty, 1.0
    if mode == "seq-mean-token-sum":
        return (per_token_loss * m).sum(), non_empty, 1e-6
    return (per_token_loss * m).sum(), mask.shape[0], 1e-6  # ...-sum-norm, norm = batch size


def tunix_grpo_loss(log_probs, old, ref, advantages, mask, *, beta, kl_loss_mode, epsilon,
                    epsilon_high, loss_agg_mode, loss_algo):  # fmt: skip
    """algo_core.grpo_loss_fn: log ratio clamped to ±20 (the gspo-token ratio's value the
    sequence's mean, clamped at 10), max(−A·r, −A·clip(r)) per token, the KL of
    common.compute_kl_divergence, policy and β·KL sums over the policy's denominator."""
    log_ratio = np.clip(log_probs - old, -20.0, 20.0)
    if loss_algo == "gspo-token":
        seq_mean = (log_ratio * mask).sum(-1) / np.maximum(mask.sum(-1), 1)
        log_ratio = np.minimum(np.broadcast_to(seq_mean[:, None], mask.shape), 10.0)
    ratio = np.exp(log_ratio)
    adv = advantages[:, None]
    per_token = np.maximum(-adv * ratio, -adv * np.clip(ratio, 1 - epsilon, 1 + epsilon_high))
    total, denominator, min_denominator = tunix_aggregate(per_token, mask, loss_agg_mode)
    if beta:
        kl = {
            "kl": log_probs - ref,
            "mse_kl": 0.5 * np.square(log_probs - ref),
            "low_var_kl": np.exp(ref - log_probs) - (ref - log_probs) - 1,
        }[kl_loss_mode]
        total = total + beta * tunix_aggregate(kl, mask, loss_agg_mode)[0]
    return total / max(denominator, min_denominator)


TUNIX_CASES = {  # name → (advantage_estimator, GRPOConfig / DrGRPOConfig / DAPOConfig options)
    "grpo_defaults": ("grpo", {}),
    "drgrpo_defaults": ("drgrpo", {"loss_agg_mode": "sequence-mean-token-scale"}),
    "dapo_defaults": ("grpo", {"loss_agg_mode": "token-mean", "beta": 0.0, "epsilon_high": 0.28}),
    "rloo_low_var_kl": ("rloo", {"kl_loss_mode": "low_var_kl"}),
    "mse_kl_token_sum": ("grpo", {"kl_loss_mode": "mse_kl", "loss_agg_mode": "seq-mean-token-sum"}),
    "token_sum_norm": ("grpo", {"loss_agg_mode": "sequence-mean-token-sum-norm"}),
    "gspo_token": ("grpo", {"loss_algo": "gspo-token", "epsilon": 0.05, "beta": 0.0}),
}


def test_tunix_recipes_match_a_numpy_transcription_of_tunix():
    rewards, log_probs, old, ref, mask = inputs(6)
    recipe = _recipe("def tunix_grpo_loss")["tunix_grpo_loss"]
    with jax.enable_x64(True):
        got = jax.jit(
            lambda lp: {
                name: jax.value_and_grad(
                    lambda lp, e=estimator, o=options: recipe(
                        rewards, lp, old, ref, mask, num_generations=G, advantage_estimator=e, **o
                    )
                )(lp)
                for name, (estimator, options) in TUNIX_CASES.items()
            }
        )(log_probs)
    for name, (estimator, options) in TUNIX_CASES.items():
        o = dict(
            beta=0.04, kl_loss_mode="kl", epsilon=0.2, epsilon_high=None,
            loss_agg_mode="sequence-mean-token-mean", loss_algo="grpo",
        )  # fmt: skip
        o.update(options)
        o["epsilon_high"] = o["epsilon_high"] or o["epsilon"]
        advantages = tunix_advantages(rewards, G, estimator)

        def value(lp, o=o, advantages=advantages):
            return tunix_grpo_loss(lp, old, ref, advantages, mask, **o)

        _compare(got[name], value, log_probs)
