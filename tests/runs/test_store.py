"""A run's description on disk (``run.json``, the policy file's config) is strict JSON and
reads back as the config it was written from, non-finite fields included."""

import json
import math

import pytest

from pgjax import output
from pgjax.algos import impala, ppo
from pgjax.runs import registry, store


def _strict(text: str):
    """JSON as any parser reads it: NaN, Infinity and -Infinity are refused."""

    def refuse(constant):
        raise ValueError(f"not strict JSON: {constant}")

    return json.loads(text, parse_constant=refuse)


# V-trace's untruncated ratios: ρ̄ = c̄ = ∞ (IMPALA's ablation without truncation)
UNTRUNCATED = store.RunSpec(
    "impala", "CartPole-v1", impala.IMPALAConfig(rho_bar=math.inf, c_bar=math.inf), (0, 1)
)


def test_run_json_is_strict_json_and_reads_back_a_non_finite_field(tmp_path):
    store.write_status(tmp_path, UNTRUNCATED, "running")
    written = _strict((tmp_path / store.RUN_FILE).read_text())
    assert written["config"]["rho_bar"] == "inf" and written["config"]["c_bar"] == "inf"
    assert store.read_spec(tmp_path) == UNTRUNCATED


def test_the_metrics_file_of_a_run_with_a_non_finite_field_is_written(tmp_path):
    # pgjax train writes the run's description into metrics.json, whose writer refuses
    # what strict JSON cannot hold (it raised on this description before). The command
    # line refuses a non-finite --set value; a config built in Python can hold one.
    path = output.write_json(tmp_path / "metrics.json", UNTRUNCATED.as_dict())
    assert _strict(path.read_text())["config"]["pg_rho_bar"] == 1


def test_config_dicts_round_trip_an_infinite_float_as_text():
    config = ppo.PPOConfig(max_grad_norm=math.inf)
    fields = registry.config_as_dict(config)
    assert fields["max_grad_norm"] == "inf"
    assert registry.config_from_dict("ppo", fields) == config


@pytest.mark.parametrize(("text", "read"), [("nan", "nan"), ("-inf", "-inf"), ("big", "'big'")])
def test_a_value_its_field_refuses_is_named_whatever_its_text(text, read):
    # "nan" and "-inf" read back as the floats, which max_grad_norm's check (> 0) refuses
    # as it refuses them from Python; other text stays text, refused as not a number
    fields = {**registry.config_as_dict(ppo.PPOConfig()), "max_grad_norm": text}
    with pytest.raises(ValueError, match=f"max_grad_norm must be None or > 0, got {read}$"):
        registry.config_from_dict("ppo", fields)


def test_a_run_json_written_with_infinity_as_before_still_reads(tmp_path):
    contents = {**UNTRUNCATED.as_dict(), "pgjax_version": "0.3.0.dev0", "status": "running"}
    contents["config"] = {**contents["config"], "rho_bar": math.inf, "c_bar": math.inf}
    (tmp_path / store.RUN_FILE).write_text(json.dumps(contents, indent=1))
    assert "Infinity" in (tmp_path / store.RUN_FILE).read_text()
    assert store.read_spec(tmp_path) == UNTRUNCATED
