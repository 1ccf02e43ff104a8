"""DaggerConfig checks every field at construction and names the field in its error."""

from __future__ import annotations

import dataclasses
import math

import pytest

from drift_policy.dagger import DaggerConfig, ExpertGate

NAN, INF = math.nan, math.inf

BAD = {
    "algo": ["dagger", 3, None],
    "offline_epochs": [0, -1, 1.5, True, "3"],
    "online_iterations": [-1, 2.0, True, 1000],  # 1000: beyond the online seed band
    "batch_size": [0, 2.5, False],
    "lr": [0, -1e-3, NAN, INF, "0.1", True],
    "lr_warmup_steps": [-1, 2.5, True, "500", None],
    "online_epochs": [0, -1.0, NAN, INF],
    "r_min": [0, 1.5, True, None],
    "r_max": [0, 2.5, True],
    "decay": ["step", 3, "Sigmoid"],
    "tau": [0, -0.5, NAN, INF, "0.5"],
    "full_rank_margin": [-1, 0.5, None],
    "rank_policy": ["Uniform", "adaptive", None],
    "final_share": [0.9, 0.5],  # without rank_policy "energy"
    "lora_alpha": [0, -1.0, NAN, INF],
    "gate": ["0.9", None, 0.9],
    "takeover_steps": [0, -3, 2.0],
    "gate_reference": [3, b"agent_pos"],
    "eval_every": [-1, 1.5],
    "eval_episodes": [0, 100_001, 2.0],
    "eval_split": ["train", None, "Test"],
    "eval_after_offline": [1, "yes", None],
    "ema_power": [0, 1.5, -0.1, NAN, "0.75"],
    "seed": [-1, 90, 1.0, None],  # 90: its online seeds would reach the validation band
    "device": ["gpu", 3, None],
    "fused_adam": ["yes", 1, None],
}


def test_every_field_has_bad_values_here():
    assert set(BAD) == {f.name for f in dataclasses.fields(DaggerConfig)}


@pytest.mark.parametrize(("name", "value"), [(n, v) for n, values in BAD.items() for v in values])
def test_a_bad_value_is_refused_naming_the_field(name, value):
    with pytest.raises(ValueError, match=name):
        DaggerConfig(**{name: value})


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"r_min": 32, "r_max": 16}, "r_min=32 is above r_max=16"),
        ({"decay": "sigmoid", "tau": None}, "the sigmoid decay needs tau"),
        ({"decay": "exponential", "tau": None}, "the exponential decay needs tau"),
        ({"rank_policy": "energy", "final_share": 1.0}, "final_share must be None or"),
        ({"rank_policy": "energy", "final_share": True}, "final_share must be None or"),
    ],
)
def test_combinations_are_checked(kwargs, message):
    with pytest.raises(ValueError, match=message):
        DaggerConfig(**kwargs)


def test_good_values_are_kept():
    config = DaggerConfig(
        algo="hg-dagger",
        online_iterations=0,
        r_max=64,
        r_min=64,
        decay="linear",
        tau=None,
        gate=ExpertGate(cos_threshold=None, distance_threshold=0.3),
        gate_reference="agent_pos",
        eval_every=0,
        eval_split="validation",
        ema_power=None,
        seed=89,
        online_epochs=0.5,
        device="cuda:1",
    )
    assert config.algorithm.name == "hg-dagger" and config.eval_split == "validation"
    assert config.to_dict()["gate"] == {
        "cos_threshold": None,
        "distance_threshold": 0.3,
        "eps": 1e-8,
    }
    assert DaggerConfig(decay="none", tau=None).decay == "none"


def test_a_checkpoint_resumes_only_its_own_settings(tmp_path):
    from drift_policy.dagger import resume

    config = DaggerConfig(algo="drift-dagger", r_min=8).to_dict()
    resume.check_config(dict(config), config, tmp_path)
    with pytest.raises(ValueError, match=r"changed: \['lr'\]"):
        resume.check_config({**config, "lr": 1e-3}, config, tmp_path)
    # A checkpoint written before the rank policies existed ran the uniform rank.
    older = {k: v for k, v in config.items() if k not in ("rank_policy", "final_share")}
    resume.check_config(older, config, tmp_path)
    relative = DaggerConfig(algo="drift-dagger", r_min=8, rank_policy="relative").to_dict()
    with pytest.raises(ValueError, match=r"changed: \['rank_policy'\]"):
        resume.check_config(older, relative, tmp_path)
    with pytest.raises(ValueError, match="other settings"):
        resume.check_config({k: v for k, v in config.items() if k != "lr"}, config, tmp_path)


def test_an_unset_decay_is_the_algorithms_default():
    # drift-dagger bootstraps at full rank and trains at r_min online; D(LR) keeps the
    # paper's sigmoid schedule; a decay given is kept.
    assert DaggerConfig().decay == "none"
    assert DaggerConfig(algo="drift-dagger-lora-sched").decay == "sigmoid"
    assert DaggerConfig(algo="hg-dagger").decay == "sigmoid"
    assert DaggerConfig(decay="sigmoid").decay == "sigmoid"
    assert DaggerConfig(decay="linear", tau=None).decay == "linear"
