"""The run configuration of a DAgger experiment and its presets (configuration instances).

A :class:`RunConfig` holds the data, network, loop and gate sizes of one run. Each preset is
an instance of it; the command line starts from the chosen preset and overrides fields.
Ranks may be fractions of ``r_max`` (the U-Net's largest layer rank), so that one preset
scales with its network: ``r_min=Fraction(1, 8)``, or ``--r-min 1/8`` on the command line.

Nothing here imports torch or MuJoCo: ``--help`` answers at once.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from fractions import Fraction
from typing import Annotated, Any, Literal

import tyro

Obs = Literal["state", "pixels_agent_pos"]
Decay = Literal["linear", "cosine", "sigmoid", "exponential", "none"]
GateMode = Literal["thresholds", "paper"]
GateOn = Literal["targets", "motions"]
ImageEncoderName = Literal["cnn", "resnet18"]
RankPolicyName = Literal["uniform", "relative", "energy"]
CameraMode = Literal["active", "fixed"]


def parse_rank(text: str) -> int | Fraction:
    """``"16"``: a rank; ``"1/8"``: that fraction of r_max (below 1)."""
    try:
        value = Fraction(text)
    except (ValueError, ZeroDivisionError):
        value = None
    if value is not None and "/" in text and 0 < value < 1:
        return value
    if value is not None and "/" not in text and value.denominator == 1 and value >= 1:
        return int(value)
    raise ValueError(f"a rank is an int >= 1 or a fraction below 1 such as 1/8, got {text!r}")


def resolve_rank(rank: int | Fraction, r_max: int) -> int:
    """The rank ``rank`` stands for in a network whose largest layer rank is ``r_max``."""
    return max(1, math.floor(r_max * rank)) if isinstance(rank, Fraction) else rank


def show_rank(rank: int | Fraction) -> str:
    return f"{rank.numerator}/{rank.denominator}" if isinstance(rank, Fraction) else str(rank)


Rank = Annotated[
    int | Fraction,
    tyro.constructors.PrimitiveConstructorSpec(
        nargs=1,
        metavar="RANK",
        instance_from_str=lambda texts: parse_rank(texts[0]),
        is_instance=lambda value: isinstance(value, int | Fraction),
        str_from_instance=lambda value: [show_rank(value)],
    ),
]


@dataclasses.dataclass(frozen=True)
class RunConfig:
    """Data, network, loop and gate settings of one run (the presets are instances).

    Checked when constructed: a value of the wrong type is a TypeError, an out-of-range one
    a ValueError naming the field. The decay, tau, rank and gate rules are the loop's own
    (:class:`drift_policy.dagger.DaggerConfig` checks them when the run is prepared).
    """

    demos: int
    """successful expert demonstrations"""
    down_dims: tuple[int, ...]
    """the U-Net's widths"""
    step_embed_dim: int
    """the U-Net's diffusion-step embedding width"""
    offline_epochs: int
    """bootstrapping epochs"""
    online_iterations: int
    """online iterations, one rollout each"""
    batch_size: int
    """batch size (the global batch under several processes)"""
    lr: float
    """Adam's learning rate"""
    r_min: Rank
    """terminal rank: an int, or a fraction of r_max such as 1/8"""
    lr_warmup_steps: int = 0
    """optimizer steps over which the learning rate rises linearly to lr (0: none)"""
    online_epochs: float = 1.0
    """passes over the whole dataset after each rollout"""
    decay: Decay | None = None
    """the rank schedule's decay function; none: no schedule (full rank offline, r_min set
    once, at the switch to online); unset: the algorithm's default (drift-dagger: none;
    the scheduled others, drift-dagger-lora-sched and the appendix variants: sigmoid, the
    paper's)"""
    tau: float | None = 0.5
    """rate of the sigmoid and exponential decays (None for the others)"""
    full_rank_margin: int = 0
    """scheduled ranks within this many of r_max train at full rank"""
    rank_policy: RankPolicyName = "uniform"
    """how the scheduled rank becomes each layer's: uniform (the paper's: min(r, the layer's
    full rank)), relative (each layer at the same fraction r / r_max of its own full rank) or
    energy (each layer at the smallest rank keeping a share of its spectral energy)"""
    final_share: float | None = None
    """the energy policy's share at r_min (None: 0.9); only with --rank-policy energy"""
    gate_mode: GateMode = "thresholds"
    """thresholds (--gate-cos, --gate-distance) or paper (the cosine threshold is the mean
    cosine of consecutive demonstration actions)"""
    gate_cos: float = 0.9
    """the expert takes over when the cosine similarity of the two normalised actions is
    below this (-1: never); with the MVS absolute targets this means a disagreement on the
    gripper"""
    gate_distance: float | None = 0.3
    """the expert takes over when the two normalised actions are further apart than this
    (Euclidean; None: no distance test)"""
    gate_on: GateOn = "targets"
    """compare the absolute targets, or the motions (action minus the measured pose)"""
    takeover_steps: int = 16
    """steps the expert keeps control once the gate fires"""
    eval_every: int = 20
    """online iterations between evaluations (0: only after bootstrapping and at the end)"""
    eval_episodes: int = 50
    """episodes per evaluation"""
    eval_batch: int = 10
    """evaluation episodes stepped together (one batched policy call)"""
    max_episode_steps: int | None = None
    """episode length limit (None: the task's 500)"""
    successful_demos_only: bool = True
    """keep only successful demonstrations (off for episodes cut too short to succeed)"""
    obs: Obs = "state"
    """what the learner sees: state vectors, or the arm camera's image and agent_pos"""
    image_size: int = 96
    """side of the square viewpoint images (pixel observations)"""
    image_encoder: ImageEncoderName = "cnn"
    """the image encoder: a small GroupNorm CNN, or torchvision's ResNet-18 with GroupNorm
    (the vision extra)"""
    image_widths: tuple[int, ...] = (32, 64, 128)
    """the cnn encoder's widths"""
    image_feature_dim: int = 64
    """the image encoder's feature width"""
    crop: int | None = None
    """square random crop in training, centre crop when acting (None: no crop)"""
    camera: CameraMode = "active"
    """active: the policy moves the camera; fixed: the camera stays at its start position
    (the environments' camera="fixed", a control for what moving it is worth)"""

    def __post_init__(self) -> None:
        check_types(self)
        positive = ("demos", "step_embed_dim", "offline_epochs", "batch_size", "takeover_steps")
        positive += ("eval_episodes", "eval_batch", "image_size", "image_feature_dim")
        for name in positive:
            if getattr(self, name) < 1:
                raise ValueError(f"RunConfig.{name} must be >= 1, got {getattr(self, name)!r}")
        for name in ("online_iterations", "full_rank_margin", "eval_every", "lr_warmup_steps"):
            if getattr(self, name) < 0:
                raise ValueError(f"RunConfig.{name} must be >= 0, got {getattr(self, name)!r}")
        for name in ("down_dims", "image_widths"):
            widths = getattr(self, name)
            if not widths or min(widths) < 1:
                raise ValueError(f"RunConfig.{name} must be widths >= 1, got {widths!r}")
        for name in ("lr", "online_epochs"):
            if not (getattr(self, name) > 0 and math.isfinite(getattr(self, name))):
                raise ValueError(f"RunConfig.{name} must be > 0, got {getattr(self, name)!r}")
        if isinstance(self.r_min, Fraction) and not 0 < self.r_min < 1:
            raise ValueError(f"RunConfig.r_min: a fraction must be in (0, 1), got {self.r_min}")
        if isinstance(self.r_min, int) and self.r_min < 1:
            raise ValueError(f"RunConfig.r_min must be >= 1, got {self.r_min!r}")
        if self.final_share is not None and (
            self.rank_policy != "energy" or not 0 < self.final_share < 1
        ):
            raise ValueError(
                "RunConfig.final_share must be None or, with rank_policy energy, in (0, 1), "
                f"got {self.final_share!r} (rank_policy {self.rank_policy})"
            )
        if self.max_episode_steps is not None and self.max_episode_steps < 1:
            raise ValueError(
                f"RunConfig.max_episode_steps must be >= 1, got {self.max_episode_steps}"
            )
        if self.crop is not None and not 1 <= self.crop <= self.image_size:
            raise ValueError(f"RunConfig.crop must be in [1, image_size], got {self.crop!r}")

    def demo_attempts(self) -> int:
        """The most demonstration attempts (seeds 0 .. this - 1) a collection may make."""
        return 3 * self.demos + 10


def check_types(instance: Any) -> None:
    """Raise TypeError unless every field of the dataclass ``instance`` holds a value of its
    annotated type (int, float, str, bool, Fraction, Literal, ``X | None``, ``tuple[X, ...]``)."""
    hints = typing.get_type_hints(type(instance), include_extras=True)
    for field in dataclasses.fields(instance):
        value = getattr(instance, field.name)
        if not _matches(value, hints[field.name]):
            raise TypeError(
                f"{type(instance).__name__}.{field.name}: {value!r} is not a {hints[field.name]}"
            )


def _matches(value: Any, hint: Any) -> bool:
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin is typing.Annotated:
        return _matches(value, args[0])
    if origin in (typing.Union, types.UnionType):
        return any(_matches(value, a) for a in args)
    if origin is typing.Literal:
        return value in args
    if origin is tuple:
        return isinstance(value, tuple) and all(_matches(v, args[0]) for v in value)
    if hint is type(None):
        return value is None
    if hint is float:
        return isinstance(value, int | float) and not isinstance(value, bool)
    if hint is int:
        return isinstance(value, int) and not isinstance(value, bool)
    return isinstance(value, hint)


_CPU = RunConfig(
    demos=20,
    down_dims=(32, 64, 128),
    step_embed_dim=128,
    offline_epochs=50,
    online_iterations=30,
    online_epochs=2.0,
    batch_size=64,
    lr=1e-3,
    r_min=16,
    full_rank_margin=2,
    takeover_steps=32,
    eval_every=10,
    eval_episodes=30,
)

_PAPER = RunConfig(
    demos=100,
    down_dims=(512, 1024, 2048),
    step_embed_dim=256,
    offline_epochs=100,
    online_iterations=100,
    batch_size=256,
    lr=1e-4,
    r_min=256,
    decay="sigmoid",  # the paper's D(RR), for every algorithm (not drift-dagger's default)
    gate_mode="paper",
    gate_distance=0.3,
    takeover_steps=32,
    eval_every=20,
    eval_episodes=50,
    obs="pixels_agent_pos",
    image_encoder="resnet18",
    crop=84,
)

PRESETS: dict[str, RunConfig] = {
    # Seconds: the tests run it.
    "smoke": RunConfig(
        demos=2,
        down_dims=(16, 32, 64),
        step_embed_dim=16,
        offline_epochs=2,
        online_iterations=2,
        batch_size=16,
        lr=1e-3,
        r_min=8,
        eval_every=1,
        eval_episodes=2,
        eval_batch=2,
        max_episode_steps=48,
        successful_demos_only=False,
        image_size=16,
        image_widths=(8, 16),
        image_feature_dim=16,
    ),
    # What `make demo` runs: the cpu preset's bootstrapping, five online iterations, one
    # evaluation of 10 episodes at the end.
    "demo": dataclasses.replace(_CPU, online_iterations=5, eval_every=0, eval_episodes=10),
    # A real run for a 2-core machine: state observations, a (32, 64, 128) U-Net whose
    # largest layer rank is 128, r_min 16.
    "cpu": _CPU,
    # As cpu with the (128, 256, 512) U-Net the authors' code shipped (r_max 512) and
    # r_min = r_max / 8.
    "cpu-large": dataclasses.replace(_CPU, down_dims=(128, 256, 512), r_min=Fraction(1, 8)),
    # Learning from the arm camera: the viewpoint image (96 x 96, random 84 x 84 crops) and
    # agent_pos through a small GroupNorm CNN, 40 online iterations.
    "cpu-pixels": dataclasses.replace(
        _CPU, online_iterations=40, obs="pixels_agent_pos", image_widths=(16, 32), crop=84
    ),
    # The paper's setting, for a GPU: RGB viewpoint and agent_pos through a ResNet-18 with
    # GroupNorm, the (512, 1024, 2048) U-Net, r_min 256, sigmoid decay tau 0.5, batch 256,
    # Adam lr 1e-4, 100 demonstrations, 100 bootstrapping epochs, 100 online iterations, 50
    # evaluation episodes every 20 iterations, and the paper's gate rule plus our distance
    # test (on absolute MVS targets the cosine alone only fires when the gripper commands
    # disagree).
    "paper": _PAPER,
}

# Where a preset differs by task: the paper's microwave runs 75 demonstrations and 35
# bootstrapping epochs. robosuite's Lift and Can (the paper's tab:exp_config): 300 and 275
# demonstrations, 100 bootstrapping epochs and 100 online iterations each, on robosuite's
# 84 x 84 agentview images (random 76 x 76 crops, as Chi et al. crop robomimic's); the paper's
# gate rule, which gave it cosine thresholds of 0.94 (Lift) and 0.95 (Can) on its experts'
# data, is applied to our demonstrations. On the CPU the demonstrations scale with the
# paper's counts (the cpu preset's 20 per 100 of pick and place): 60 for Lift, 55 for Can.
# The occluded task from pixels learns little from 20 demonstrations
# (3 % success after bootstrapping, 17 % after 40 iterations, validation seeds); with 50
# demonstrations and 60 iterations of one pass each it reaches 23 % and 33 % in 45 minutes,
# 100 demonstrations, 30 epochs and 40 iterations 23 % and 37 % in 52: chosen on validation
# seeds (one seed each, so the two are not told apart) for the shorter run.
TASK_PRESETS: dict[tuple[str, str], RunConfig] = {
    ("paper", "microwave"): dataclasses.replace(_PAPER, demos=75, offline_epochs=35),
    ("cpu-pixels", "occluded"): dataclasses.replace(
        PRESETS["cpu-pixels"], demos=50, online_iterations=60, online_epochs=1.0
    ),
    ("paper", "lift"): dataclasses.replace(_PAPER, demos=300, image_size=84, crop=76),
    ("paper", "can"): dataclasses.replace(_PAPER, demos=275, image_size=84, crop=76),
    ("cpu", "lift"): dataclasses.replace(_CPU, demos=60),
    ("cpu", "can"): dataclasses.replace(_CPU, demos=55),
}


def preset_for(preset: str, task: str) -> RunConfig:
    """The preset's configuration for ``task``; a KeyError names the presets."""
    if preset not in PRESETS:
        raise KeyError(f"no preset {preset!r}; the presets are {list(PRESETS)}")
    return TASK_PRESETS.get((preset, task), PRESETS[preset])
