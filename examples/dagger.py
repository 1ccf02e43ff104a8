"""DRIFT-DAgger and its baselines on an MVS task, headless, resumable.

    .venv/bin/python examples/dagger.py --algo drift-dagger --task pick_place --preset cpu
    .venv/bin/python examples/dagger.py --algo hg-dagger --preset cpu --seed 1
    .venv/bin/python examples/dagger.py --algo drift-dagger --decay linear --r-min 1/8
    .venv/bin/python examples/dagger.py --preset cpu-large --show-config

What it does, top to bottom:

1. Demonstrations: the scripted expert's successful episodes (``reset(seed=k)`` for
   k = 0, 1, ...), collected once into ``OUT/demos/`` and reused by every run that asks for
   the same task, observations and count (or ``--demos-path PATH`` for an existing dataset).
2. The learner: the reference diffusion policy (:mod:`drift_policy.diffusion`) sized by the
   preset, predicting each chunk relative to the measured pose, with the gripper's measured
   opening hidden from it (it copies its own last gripper command otherwise).
3. The loop (:class:`drift_policy.dagger.DaggerRunner`): offline bootstrapping, then online
   iterations (one rollout each, then training on everything), metrics in
   ``RUN/metrics.jsonl``, a checkpoint after every epoch and iteration.
4. At the end: ``RUN/summary.json``, eval videos ``RUN/videos/*.mp4``, the plots of
   ``examples/plot_results.py`` in ``RUN/plots/`` and the run's table on stdout.

**Settings and resuming.** A run is defined by its experiment: the algorithm, task,
observations, preset, seed, device, evaluation split, demonstrations and every preset value
a flag overrides (``--decay``, ``--r-min``, ...). Its folder,
``OUT/TASK-OBS-PRESET/VARIANT-sSEED``, names the algorithm and every flag that differs from
the preset (``drift-dagger-decay=linear-r_min=1of8-s0``), so two variants never share a
folder. Run the same command again after a crash or a kill and it continues from the last
complete epoch or iteration (it says so), or, for a finished run, prints its table and stops
(with ``--videos N`` it first films the finished policy from the checkpoint, training nothing).
Options that do not change what is computed are not settings and may differ between the
parts of a resumed run: ``--out`` and ``--run-dir`` (where), ``--threads`` (speed; each part's
threads and load are recorded in the summary's ``sessions``), ``--videos``, ``--plots``,
``--progress``. ``--fresh`` deletes the run's own files (not the cached demonstrations) and
starts over.

**Seeds** (:mod:`drift_policy.dagger.seeds`): demonstrations 0, 1, ...; online rollout j of
seed s ``10_000 + 1_000 s + j``; evaluations on the test seeds ``200_000 + k`` (reported) or,
with ``--eval-split validation``, ``100_000 + k`` (for any choice made while developing).

**Several processes.** ``torchrun --nproc_per_node=N examples/dagger.py ...`` (with
``--nnodes``, ``--node-rank`` and ``--rdzv-*`` on several machines) trains data-parallel:
NCCL on CUDA (process k on ``cuda:LOCAL_RANK``), gloo on the CPU. The preset's batch is the
global batch and must divide by N (otherwise the run stops before anything starts, naming
both numbers). Process 0 collects the demonstrations, rolls out, writes the run folder and
prints; every process reads the demonstrations and, to resume, the checkpoint and online
store, so the run folder must be visible to all of them (one machine, or a shared
filesystem). Kill the whole job and start the same command to resume. README: "More than one
GPU or machine".

Presets (``--show-config`` prints one resolved): ``smoke`` (seconds; the tests run it),
``demo`` (a few minutes: what ``make demo`` runs), ``cpu`` (a real run for a 2-core machine:
state observations, a (32, 64, 128) U-Net whose largest layer rank is 128, r_min = 16),
``cpu-large`` (as ``cpu`` with the (128, 256, 512) U-Net and r_min = r_max / 8),
``cpu-pixels`` (as ``cpu`` from the arm camera's image and agent_pos, a small GroupNorm CNN,
40 online iterations) and ``paper`` (the paper's setting, for a GPU: RGB and agent_pos through
a ResNet-18 with GroupNorm, the (512, 1024, 2048) U-Net, r_min 256, batch 256; pick and place
100 demonstrations, 100 epochs, 100 iterations, microwave 75, 35, 100).

torch, MuJoCo and drift are imported inside the functions that use them, after the command
line is parsed, so that ``--help`` answers at once.
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Callable
from fractions import Fraction
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, Literal

import cli
import collect_demos
import plot_results

if TYPE_CHECKING:
    import gymnasium as gym

    from drift_envs.data import EpisodeDataset
    from drift_policy.dagger import DaggerConfig, DaggerRunner
    from drift_policy.dagger.world import World
    from drift_policy.diffusion import DiffusionPolicy

# The choices of --algo and --task, written out so that --help needs no import of torch or
# MuJoCo; main() (and a test) check them against drift_policy.dagger.ALGORITHMS and
# drift_envs.TASKS.
Algo = Literal["bc", "hg-dagger", "drift-dagger", "drift-dagger-lora", "drift-dagger-lora-sched"]
Task = collect_demos.Task
Obs = Literal["state", "pixels_agent_pos"]
Decay = Literal["linear", "cosine", "sigmoid", "exponential", "none"]
GateMode = Literal["thresholds", "paper"]
ImageEncoderName = Literal["cnn", "resnet18"]
GateOn = Literal["targets", "motions"]
Split = Literal["validation", "test"]

GRIPPER_OPENING = 9  # index of the measured opening in agent_pos (drift_envs.spaces)


def parse_rank(text: str) -> int | Fraction:
    """``"16"``: a rank; ``"1/8"``: that fraction of r_max (below 1), so presets scale."""
    value = Fraction(text)
    if "/" in text and 0 < value < 1:
        return value
    if "/" not in text and value.denominator == 1 and value >= 1:
        return int(value)
    raise ValueError(f"a rank must be an int >= 1 or a fraction below 1 such as 1/8, got {text!r}")


def resolve_rank(rank: int | Fraction, r_max: int) -> int:
    """A rank of the settings for a network whose largest layer rank is ``r_max``."""
    return max(1, math.floor(r_max * rank)) if isinstance(rank, Fraction) else rank


Rank = Annotated[int | Fraction, parse_rank]


@dataclasses.dataclass(frozen=True)
class Preset:
    """Data, network and loop sizes of one preset, checked when it is defined (a misspelt
    field is a TypeError at import, a bad value a ValueError)."""

    demos: int  # successful expert demonstrations
    down_dims: tuple[int, ...]  # the U-Net's widths
    step_embed_dim: int  # the U-Net's diffusion-step embedding
    offline_epochs: int
    online_iterations: int
    batch_size: int
    lr: float
    r_min: int | Fraction  # an int, or a fraction of r_max
    online_epochs: float = 1.0  # passes over the whole dataset after each rollout
    decay: Decay = "sigmoid"
    tau: float | None = 0.5  # the sigmoid and exponential decays' rate
    full_rank_margin: int = 0
    # The gate (README: "DRIFT-DAgger", with the measurements behind it): the expert takes
    # over when the cosine similarity of the two normalised actions drops below gate_cos,
    # which with the MVS absolute targets means a disagreement on the gripper, or when the
    # two targets are more than gate_distance apart (Euclidean, normalised units: several
    # centimetres, or the gripper half-way off). gate_mode "paper": the cosine threshold is
    # the mean cosine of consecutive demonstration actions, and no distance test.
    gate_mode: GateMode = "thresholds"
    gate_cos: float = 0.9
    gate_distance: float | None = 0.3
    gate_on: GateOn = "targets"  # "motions": compare action minus the measured pose
    takeover_steps: int = 16
    eval_every: int = 20  # online iterations between evaluations (0: only at the end)
    eval_episodes: int = 50
    eval_batch: int = 10  # evaluation episodes stepped together (one batched policy call)
    max_episode_steps: int | None = None  # None: the task's 500
    successful_demos_only: bool = True  # False for episodes cut too short to succeed
    obs: Obs = "state"  # what the learner sees (--obs overrides it)
    image_size: int = 96  # square viewpoint images (pixel observations)
    image_encoder: ImageEncoderName = "cnn"  # "resnet18": torchvision's, GroupNorm (vision extra)
    image_widths: tuple[int, ...] = (32, 64, 128)  # the "cnn" encoder's widths
    image_feature_dim: int = 64
    crop: int | None = None  # square random crop in training, centre crop when acting

    def __post_init__(self) -> None:
        cli.check_types(self)
        positive = ("demos", "step_embed_dim", "offline_epochs", "batch_size", "takeover_steps")
        for name in (*positive, "eval_episodes", "eval_batch", "image_size", "image_feature_dim"):
            if getattr(self, name) < 1:
                raise ValueError(f"Preset.{name} must be >= 1, got {getattr(self, name)!r}")
        for name in ("online_iterations", "full_rank_margin", "eval_every"):
            if getattr(self, name) < 0:
                raise ValueError(f"Preset.{name} must be >= 0, got {getattr(self, name)!r}")
        if not (self.down_dims and min(self.down_dims) >= 1 and min(self.image_widths) >= 1):
            raise ValueError(f"Preset: bad widths {self.down_dims}, {self.image_widths}")
        if not (self.lr > 0 and self.online_epochs > 0):
            raise ValueError(f"Preset: lr and online_epochs must be > 0, got {self}")
        if isinstance(self.r_min, Fraction) and not 0 < self.r_min < 1:
            raise ValueError(f"Preset.r_min: a fraction must be in (0, 1), got {self.r_min}")
        if isinstance(self.r_min, int) and self.r_min < 1:
            raise ValueError(f"Preset.r_min must be >= 1, got {self.r_min}")
        if self.decay in ("sigmoid", "exponential") and not (self.tau and self.tau > 0):
            raise ValueError(f"Preset: the {self.decay} decay needs tau > 0, got {self.tau}")
        if self.crop is not None and not 1 <= self.crop <= self.image_size:
            raise ValueError(f"Preset.crop must be in [1, image_size], got {self.crop}")
        if not -1 <= self.gate_cos <= 1:
            raise ValueError(f"Preset.gate_cos must be in [-1, 1], got {self.gate_cos}")
        if self.gate_distance is not None and not 0 <= self.gate_distance < math.inf:
            raise ValueError(f"Preset.gate_distance must be >= 0, got {self.gate_distance}")


PRESETS: dict[str, Preset] = {
    "smoke": Preset(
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
    "cpu": Preset(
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
    ),
    # The paper's setting (its sections 6 and appendix, table "configurations"): RGB viewpoint
    # plus agent_pos through a ResNet-18 with GroupNorm, the (512, 1024, 2048) U-Net
    # (r_max 2048), r_min 256, sigmoid decay tau 0.5 with no margin, batch 256, Adam lr 1e-4;
    # pick and place 100 demonstrations, 100 bootstrapping epochs, 100 online iterations (the
    # microwave's 75 and 35 are in TASK_PRESETS); 50 evaluation episodes every 20 iterations.
    # The gate: the paper's rule (the cosine threshold is the mean cosine of consecutive
    # demonstration actions: 0.993 on our pick and place, 0.968 on our microwave) plus our
    # distance test, because on absolute MVS targets the cosine alone only fires when the
    # gripper commands disagree (README, "The gate").
    "paper": Preset(
        demos=100,
        down_dims=(512, 1024, 2048),
        step_embed_dim=256,
        offline_epochs=100,
        online_iterations=100,
        batch_size=256,
        lr=1e-4,
        r_min=256,
        gate_mode="paper",
        gate_distance=0.3,
        takeover_steps=32,
        eval_every=20,
        eval_episodes=50,
        obs="pixels_agent_pos",
        image_encoder="resnet18",
        crop=84,
    ),
}
# make demo: the cpu preset's bootstrapping, then five online iterations and one evaluation.
PRESETS["demo"] = dataclasses.replace(
    PRESETS["cpu"], online_iterations=5, eval_every=0, eval_episodes=10
)
# The size the authors' code shipped (issue 13): r_max 512, r_min = 64.
PRESETS["cpu-large"] = dataclasses.replace(
    PRESETS["cpu"], down_dims=(128, 256, 512), r_min=Fraction(1, 8)
)
# Learning from the arm camera on a 2-core CPU: the cpu preset with the viewpoint image
# (96 x 96, random 84 x 84 crops) and agent_pos through a small GroupNorm CNN with a
# spatial-softmax pool; 40 online iterations (found on the validation seeds: hg-dagger
# reached 0.77 after 30 and 0.90 after 40).
PRESETS["cpu-pixels"] = dataclasses.replace(
    PRESETS["cpu"],
    online_iterations=40,
    obs="pixels_agent_pos",
    image_widths=(16, 32),
    crop=84,
)
# Where a preset differs by task: the paper's microwave runs 75 demonstrations and 35
# bootstrapping epochs.
TASK_PRESETS: dict[tuple[str, str], Preset] = {
    ("paper", "microwave"): dataclasses.replace(PRESETS["paper"], demos=75, offline_epochs=35),
}


def preset_for(preset: str, task: str) -> Preset:
    """The preset's settings for ``task``."""
    return TASK_PRESETS.get((preset, task), PRESETS[preset])


@dataclasses.dataclass
class Args:
    algo: Algo = "drift-dagger"
    """the algorithm (drift_policy.dagger.ALGORITHMS)"""
    task: Task = "pick_place"
    """the task (drift_envs.TASKS)"""
    obs: Obs | None = None
    """what the learner sees: state vectors, or the arm camera's image and agent_pos
    (none: the preset's)"""
    preset: str = "cpu"
    """data, network and loop sizes (the module docstring describes each)"""
    seed: int = 0
    """training seed: initial weights, batches, sampling and the online rollouts' seeds"""
    eval_split: Split = "test"
    """evaluation seeds: test (200000 + k, the reported ones) or validation (100000 + k,
    for choices made while developing)"""
    demos: int | None = None
    """number of expert demonstrations"""
    demos_path: str | None = None
    """an existing demonstration dataset to use (none: collected into OUT/demos)"""
    offline_epochs: int | None = None
    """bootstrapping epochs"""
    online_iterations: int | None = None
    """online iterations, one rollout each"""
    online_epochs: float | None = None
    """passes over the whole dataset after each rollout"""
    eval_episodes: int | None = None
    """episodes per evaluation"""
    decay: Decay | None = None
    """the rank schedule's decay function; none: no schedule (r_min set once, at the switch
    to online)"""
    tau: float | None = None
    """rate of the sigmoid and exponential decays"""
    r_min: Rank | None = None
    """terminal rank: an int, or a fraction of r_max such as 1/8"""
    gate_mode: GateMode | None = None
    """thresholds (--gate-cos, --gate-distance) or paper (the cosine threshold is the mean
    cosine of consecutive demonstration actions; no distance test unless --gate-distance is
    given)"""
    gate_cos: float | None = None
    """the gate fires when the cosine similarity of the two normalised actions is below this
    (-1: never)"""
    gate_distance: float | None = None
    """the gate fires when the two normalised actions are further apart than this (inf: no
    distance test)"""
    gate_on: GateOn | None = None
    """compare the absolute targets, or the motions (action minus the measured pose)"""
    takeover_steps: int | None = None
    """steps the expert keeps control once the gate fires"""
    device: str = "auto"
    """torch device; auto: CUDA when present, else the CPU"""
    out: str = "runs"
    """root folder of the runs and the cached demonstrations (OUT/demos)"""
    run_dir: str | None = None
    """the run's folder (none: OUT/TASK-OBS-PRESET/VARIANT-sSEED)"""
    threads: int | None = None
    """torch CPU threads (none: torch's default); not a setting of the run"""
    videos: int = 2
    """how many learner-only evaluation episodes to write as mp4 at the end (a count; for a
    finished run, from its checkpoint)"""
    plots: bool = True
    """draw the run's plots into RUN/plots at the end"""
    progress: bool = True
    """show progress bars"""
    fresh: bool = False
    """delete this run's checkpoint, metrics, online data, videos and plots (not the cached
    demonstrations) and start over"""
    show_config: bool = False
    """print the resolved configuration (preset plus flags) as JSON and exit"""


# Args fields that override the preset field of the same name.
OVERRIDES = (
    "demos",
    "offline_epochs",
    "online_iterations",
    "online_epochs",
    "eval_episodes",
    "decay",
    "tau",
    "r_min",
    "gate_mode",
    "gate_cos",
    "gate_distance",
    "gate_on",
    "takeover_steps",
)


def _preset_values(name: str) -> str:
    values = [f"{p} {cli.show(getattr(preset, name))}" for p, preset in PRESETS.items()]
    return "the preset's: " + ", ".join(values)


def parse_args(argv: list[str] | None = None) -> Args:
    defaults = {name: _preset_values(name) for name in OVERRIDES}
    description = __doc__.split("\n\n")[0]
    return cli.parse(Args, argv, description, defaults, choices={"preset": list(PRESETS)})


# -- the experiment: what defines a run ---------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Experiment:
    """Everything that defines a run (two runs with equal experiments compute the same
    thing): the command line's choices and the preset with the flags applied."""

    algo: Algo
    task: Task
    obs: Obs
    preset: str
    seed: int
    device: str
    eval_split: Split
    demos_path: str | None
    settings: Preset


def resolve(args: Args) -> Experiment:
    """The experiment of a command line: the preset with every given flag applied."""
    import torch

    from drift_policy.dagger import seeds

    preset = preset_for(args.preset, args.task)
    given = {name: getattr(args, name) for name in OVERRIDES if getattr(args, name) is not None}
    if given.get("gate_distance") == math.inf:
        given["gate_distance"] = None  # no distance test
    if given.get("gate_mode") == "paper" and preset.gate_mode != "paper":
        given.setdefault("gate_distance", None)  # the paper's gate has none
    given["obs"] = observations(args)
    device = args.device
    if device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    settings = dataclasses.replace(preset, **given)
    seeds.check_disjoint(
        args.seed, settings.online_iterations, settings.eval_episodes, demo_attempts(settings)
    )
    return Experiment(
        algo=args.algo,
        task=args.task,
        obs=settings.obs,
        preset=args.preset,
        seed=args.seed,
        device=device,
        eval_split=args.eval_split,
        demos_path=args.demos_path,
        settings=settings,
    )


def _token(value: Any) -> str:
    if isinstance(value, Fraction):
        return f"{value.numerator}of{value.denominator}"
    return cli.show(value)


def observations(args: Args) -> Obs:
    """``--obs``, or the preset's observations."""
    return args.obs if args.obs is not None else preset_for(args.preset, args.task).obs


def variant_name(args: Args) -> str:
    """The algorithm and every flag whose value differs from the preset's."""
    preset = preset_for(args.preset, args.task)
    parts = [args.algo]
    for name in OVERRIDES:
        value = getattr(args, name)
        if value is not None and value != getattr(preset, name):
            parts.append(f"{name}={_token(value)}")
    if args.eval_split != "test":
        parts.append(f"eval_split={args.eval_split}")
    if args.demos_path is not None:
        parts.append(f"demos_path={Path(args.demos_path).stem}")
    return "-".join(parts)


def run_folder(args: Args) -> Path:
    if args.run_dir is not None:
        return Path(args.run_dir)
    group = f"{args.task}-{observations(args)}-{args.preset}"
    return Path(args.out) / group / f"{variant_name(args)}-s{args.seed}"


def as_json(value: Any) -> Any:
    """Dataclasses, tuples and fractions as JSON values (a fraction as "1/8")."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        value = dataclasses.asdict(value)
    return json.loads(json.dumps(value, default=str))


# -- the run folder ------------------------------------------------------------------------

SETTINGS = "settings.json"
RUN_FILES = ("checkpoint.pt", "metrics.jsonl", "summary.json", SETTINGS, "args.json")
RUN_FOLDERS = ("online.zarr", "videos", "plots")


def _flat(document: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in document.items():
        if isinstance(value, dict):
            out.update(_flat(value, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = value
    return out


def check_same_experiment(run_dir: Path, experiment: Experiment) -> None:
    """Refuse to resume a run folder that holds another experiment (display options and
    --threads are not part of it)."""
    path = run_dir / SETTINGS
    if not (path.exists() and (run_dir / "checkpoint.pt").exists()):
        return
    saved = _flat(json.loads(path.read_text())["experiment"])
    now = _flat(as_json(experiment))
    changed = {
        k: (saved.get(k), now.get(k)) for k in sorted({*saved, *now}) if saved.get(k) != now.get(k)
    }
    if changed:
        raise SystemExit(
            f"{run_dir} holds a run of another experiment; (saved, now): {changed}.\n"
            "Use another --run-dir, or --fresh to delete that run and start over."
        )


def clear_run_folder(run_dir: Path) -> list[str]:
    """Delete the run's own files (never the cached demonstrations); what was deleted."""
    import shutil

    deleted = []
    for name in RUN_FILES:
        if (run_dir / name).exists():
            (run_dir / name).unlink()
            deleted.append(name)
    for name in RUN_FOLDERS:
        if (run_dir / name).exists():
            shutil.rmtree(run_dir / name)
            deleted.append(name + "/")
    for stale in run_dir.glob(".checkpoint.pt.*.tmp"):
        stale.unlink()
    return deleted


# -- the pieces of a run -------------------------------------------------------------------


def env_kwargs(experiment: Experiment) -> dict[str, Any]:
    settings = experiment.settings
    kwargs: dict[str, Any] = {"obs_type": experiment.obs}
    if experiment.obs != "state":
        kwargs.update(width=settings.image_size, height=settings.image_size)
    if settings.max_episode_steps is not None:
        kwargs["max_episode_steps"] = settings.max_episode_steps
    return kwargs


def obs_names(experiment: Experiment) -> dict[str, str]:
    """Policy observation key -> the flat name the env and the datasets use."""
    if experiment.obs == "state":
        return {"agent_pos": "agent_pos", "environment_state": "environment_state"}
    return {"agent_pos": "agent_pos", "viewpoint": "pixels/viewpoint"}


def demos_path(args: Args, experiment: Experiment) -> Path:
    """Where the demonstrations are cached: one dataset per task, observations, count and
    version of drift_envs (a new version may move the robot's start or the expert, so its
    demonstrations are collected anew)."""
    if experiment.demos_path is not None:
        return Path(experiment.demos_path)
    import drift_envs

    settings = experiment.settings
    size = f"-{settings.image_size}px" if experiment.obs != "state" else ""
    steps = f"-max{settings.max_episode_steps}" if settings.max_episode_steps else ""
    version = f"-envs{drift_envs.__version__}"
    name = f"{experiment.task}-{experiment.obs}{size}-{settings.demos}{steps}{version}.zarr"
    return Path(args.out) / "demos" / name


def demo_attempts(settings: Preset) -> int:
    """The most demonstration attempts (seeds 0 .. this - 1) a collection may make."""
    return 3 * settings.demos + 10


class Subset:
    """The first episodes of a dataset, as the loop's episode source."""

    def __init__(self, dataset: EpisodeDataset, count: int) -> None:
        self.dataset, self.indices = dataset, list(range(count))

    def __len__(self) -> int:
        return len(self.indices)

    @property
    def lengths(self) -> Any:
        return self.dataset.lengths[self.indices]

    def read(self, episode: int, name: str, start: int = 0, stop: int | None = None) -> Any:
        return self.dataset.read(self.indices[episode], name, start, stop)


def make_policy(experiment: Experiment, env: gym.Env) -> DiffusionPolicy:
    from drift_policy.diffusion import DiffusionPolicy, PolicyConfig

    settings, space = experiment.settings, env.observation_space
    shapes: dict[str, tuple[int, ...]] = {"agent_pos": space["agent_pos"].shape}
    if experiment.obs == "state":
        shapes["environment_state"] = space["environment_state"].shape
    else:
        h, w, c = space["pixels"]["viewpoint"].shape
        shapes["viewpoint"] = (c, h, w)
    action_dim = env.action_space.shape[0]
    config = PolicyConfig(
        action_dim=action_dim,
        obs_shapes=shapes,
        action_reference="agent_pos",
        relative_action_dims=tuple(d for d in range(action_dim) if d != GRIPPER_OPENING),
        hidden_state_dims={"agent_pos": (GRIPPER_OPENING,)},
        down_dims=settings.down_dims,
        diffusion_step_embed_dim=settings.step_embed_dim,
        image_encoder=settings.image_encoder,
        image_widths=settings.image_widths,
        image_feature_dim=settings.image_feature_dim,
        crop_shape=None if settings.crop is None else (settings.crop, settings.crop),
    )
    return DiffusionPolicy(config)


def make_gate_cos(settings: Preset, demos: Subset | None, env: gym.Env) -> float | None:
    """The gate's cosine threshold: the preset's, or the paper's rule on the demonstrations
    (None in paper mode without demonstrations: --show-config)."""
    if settings.gate_mode == "thresholds":
        return settings.gate_cos
    if demos is None:
        return None
    from drift_policy.dagger import ActionScale, paper_cos_threshold

    actions = [demos.read(i, "actions") for i in range(len(demos))]
    return paper_cos_threshold(actions, ActionScale(env.action_space))


def dagger_config(experiment: Experiment, r_max: int, gate_cos: float) -> DaggerConfig:
    from drift_policy.dagger import DaggerConfig, ExpertGate

    s = experiment.settings
    return DaggerConfig(
        algo=experiment.algo,
        offline_epochs=s.offline_epochs,
        online_iterations=s.online_iterations,
        online_epochs=s.online_epochs,
        batch_size=s.batch_size,
        lr=s.lr,
        r_min=resolve_rank(s.r_min, r_max),
        decay=s.decay,
        tau=s.tau,
        full_rank_margin=s.full_rank_margin,
        gate=ExpertGate(cos_threshold=gate_cos, distance_threshold=s.gate_distance),
        takeover_steps=s.takeover_steps,
        gate_reference="agent_pos" if s.gate_on == "motions" else None,
        eval_every=s.eval_every,
        eval_episodes=s.eval_episodes,
        eval_split=experiment.eval_split,
        seed=experiment.seed,
        device=experiment.device,
        fused_adam=experiment.device == "cpu",
    )


def online_store(run_dir: Path, env_id: str, kwargs: dict[str, Any], algo: str) -> Any:
    """The run's online rollouts: reopened when resuming, new otherwise."""
    from drift_envs.data import EpisodeDataset

    path = run_dir / "online.zarr"
    if (run_dir / "checkpoint.pt").exists() and path.exists():
        return EpisodeDataset.open(path, mode="a")
    return EpisodeDataset.create(
        path,
        env_id=env_id,
        env_kwargs=kwargs,
        overwrite=True,
        metadata={"source": f"online rollouts of {algo}, examples/dagger.py"},
    )


def _env_factory(env_id: str, kwargs: dict[str, Any]) -> Callable[[], gym.Env]:
    import gymnasium as gym

    return lambda: gym.make(env_id, **kwargs)


class EveryOther:
    """Captures every second step into a video (25 fps from 50 Hz control)."""

    def __init__(self, video: Any) -> None:
        self.video, self.steps = video, 0

    def capture(self, env: gym.Env) -> None:
        if self.steps % 2 == 0:
            self.video.capture(env)
        self.steps += 1


def write_videos(runner: DaggerRunner, experiment: Experiment, count: int) -> list[Path]:
    """``count`` learner-only episodes on the first evaluation seeds, as mp4."""
    import gymnasium as gym
    import torch

    import drift_envs
    from drift_envs.video import EpisodeVideo
    from drift_policy.dagger import RolloutConfig, run_rollout
    from drift_policy.dagger.seeds import evaluation_seeds

    render = {"render_mode": "rgb_array", "render_width": 320, "render_height": 240}
    env = gym.make(drift_envs.TASKS[experiment.task], **env_kwargs(experiment), **render)
    config = RolloutConfig(obs_names=runner.obs_names, obs_horizon=runner.policy.obs_horizon)
    seeds = evaluation_seeds(experiment.eval_split, count)
    folder = runner.run_dir / "videos"
    print(f"writing {count} evaluation videos (the learner alone) to {folder}")
    generator = torch.Generator(device=runner.device).manual_seed(seeds[0])
    paths = []
    for seed in seeds:
        path = folder / f"eval_seed{seed}.mp4"
        with EpisodeVideo(path, fps=25) as video:
            episode = run_rollout(
                env, seed, "learner", config, actor=runner.actor(generator),
                on_step=EveryOther(video).capture,
            )  # fmt: skip
        print(f"  {path.name}: {'success' if episode.success else 'failure'}, {len(episode)} steps")
        paths.append(path)
    env.close()
    return paths


def film_finished_run(args: Args, experiment: Experiment, run_dir: Path, world: World) -> None:
    """``--videos`` on a finished run: its checkpoint's policy, filmed as at the end of the
    run (nothing trains, and no file of the run changes)."""
    runner = make_runner(args, experiment, run_dir, world)
    try:
        if not runner.restore():
            raise SystemExit(f"{run_dir} has a summary but no checkpoint to film")
        if world.is_main:
            write_videos(runner, experiment, args.videos)
    finally:
        runner.online.close()  # type: ignore[attr-defined]
        runner.env.close()


def show_config(args: Args, experiment: Experiment) -> dict[str, Any]:
    """The resolved configuration: the experiment, its folder and the loop's DaggerConfig
    (the network is built on the meta device: nothing is allocated)."""
    import gymnasium as gym
    import torch

    import drift_envs
    from drift_policy.dagger.adapters import full_rank

    env = gym.make(drift_envs.TASKS[experiment.task], **env_kwargs(experiment))
    # r_max is the U-Net's: the image encoder does not change it, so the small one stands in
    # for torchvision's (which needs the vision extra) when counting.
    counted = dataclasses.replace(
        experiment, settings=dataclasses.replace(experiment.settings, image_encoder="cnn")
    )
    with torch.device("meta"):
        policy = make_policy(counted, env)
    r_max = full_rank(policy.noise_net)
    gate_cos = make_gate_cos(experiment.settings, None, env)
    config = dagger_config(experiment, r_max, -1.0 if gate_cos is None else gate_cos).to_dict()
    if gate_cos is None:
        config["gate"]["cos_threshold"] = "paper rule: mean cosine of consecutive demo actions"
    env.close()
    return {
        "variant": variant_name(args),
        "run_dir": str(run_folder(args)),
        "experiment": as_json(experiment),
        "r_max": r_max,
        "dagger_config": config,
    }


def check_choices() -> None:
    """The choices written out above agree with the libraries'."""
    import typing

    import drift_envs
    from drift_policy.dagger import ALGORITHMS

    if set(typing.get_args(Algo)) != set(ALGORITHMS) or set(typing.get_args(Task)) != set(
        drift_envs.TASKS
    ):
        raise RuntimeError("examples/dagger.py: Algo or Task disagree with the libraries")


# -- main ----------------------------------------------------------------------------------


def open_run_folder(args: Args, experiment: Experiment, run_dir: Path) -> dict[str, Any] | None:
    """``--fresh``, the experiment check, and where the run stands (said aloud): the summary
    of a complete run, None for a run to start or resume."""
    from drift_policy.dagger.resume import read_state

    if args.fresh:
        deleted = clear_run_folder(run_dir)
        print(f"--fresh: deleted {', '.join(deleted) or 'nothing'} in {run_dir}; starting over")
    check_same_experiment(run_dir, experiment)
    state = read_state(run_dir) if run_dir.is_dir() else None
    if state is None:
        print(f"new run in {run_dir}")
    elif state.is_complete(experiment.settings) and (run_dir / "summary.json").exists():
        print(
            f"{run_dir} holds a complete run ({state.epochs_done} offline epochs, "
            f"{state.iterations_done} online iterations): nothing to train; its results "
            "follow (--fresh starts it over)."
        )
        return json.loads((run_dir / "summary.json").read_text())
    return None  # the runner says from where it resumes


def start_processes(experiment: Experiment) -> World:
    """The processes of the run: torchrun's (its environment variables; the process group is
    initialised here), or this one alone. A batch that does not divide over them stops the
    run before anything starts."""
    from drift_policy.dagger.world import World

    world = World.from_environment(experiment.device)
    try:
        world.shard_size(experiment.settings.batch_size)
    except ValueError as error:
        world.close()
        raise SystemExit(f"examples/dagger.py: {error}") from None
    return world


def make_runner(args: Args, experiment: Experiment, run_dir: Path, world: World) -> DaggerRunner:
    """The demonstrations, env, policy, config and online store of the run, in a runner
    (process 0 collects the demonstrations and owns the store; the others read them)."""
    import gymnasium as gym
    import torch
    from tqdm import tqdm

    import drift_envs
    from drift_envs.data import EpisodeDataset
    from drift_policy.dagger import DaggerRunner
    from drift_policy.dagger.adapters import full_rank

    settings, env_id, kwargs = (
        experiment.settings,
        drift_envs.TASKS[experiment.task],
        env_kwargs(experiment),
    )
    if world.is_main:
        dataset = collect_demos.cached(
            demos_path(args, experiment),
            env_id,
            kwargs,
            settings.demos,
            keep_failed=not settings.successful_demos_only,
            max_attempts=demo_attempts(settings),
            progress=args.progress,
        )
        online = online_store(run_dir, env_id, kwargs, experiment.algo)
    world.barrier()  # the demonstrations and the store exist from here on
    if not world.is_main:
        dataset = EpisodeDataset.open(demos_path(args, experiment))
        online = EpisodeDataset.open(run_dir / "online.zarr")  # read on resuming only
    demos = Subset(dataset, settings.demos)
    torch.manual_seed(experiment.seed)
    env = gym.make(env_id, **kwargs)
    policy = make_policy(experiment, env)
    gate_cos = make_gate_cos(settings, demos, env)
    assert gate_cos is not None
    return DaggerRunner(
        dagger_config(experiment, full_rank(policy.noise_net), gate_cos),
        policy,
        env,
        drift_envs.make_expert(env),
        demos,
        online,
        obs_names(experiment),
        run_dir,
        make_eval_envs=lambda: gym.vector.SyncVectorEnv(
            [_env_factory(env_id, kwargs) for _ in range(settings.eval_batch)]
        ),
        progress=args.progress,
        log=tqdm.write,
        world=world,
    )


def main(args: Args) -> dict[str, Any]:
    experiment = resolve(args)
    if args.show_config:
        config = show_config(args, experiment)
        print(json.dumps(config, indent=2))
        return config
    import torch

    check_choices()
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    world = start_processes(experiment)
    try:
        return run(args, experiment, world)
    finally:
        world.close()


def run(args: Args, experiment: Experiment, world: World) -> dict[str, Any]:
    """The run on this process: process 0 opens the run folder, writes it and prints."""
    run_dir = run_folder(args)
    title = f"{experiment.algo} on {experiment.task} ({experiment.obs}, {experiment.preset})"
    title += f", run folder {run_dir}"
    if world.distributed:
        title += f", {world.size} processes"
    finished = world.broadcast(
        open_run_folder(args, experiment, run_dir) if world.is_main else None
    )
    if finished is not None:
        if args.videos > 0:
            film_finished_run(args, experiment, run_dir, world)
        if world.is_main:
            plot_results.print_run(finished, title)
        return finished
    runner = make_runner(args, experiment, run_dir, world)
    if world.is_main:
        settings_file = {"variant": variant_name(args), "experiment": as_json(experiment)}
        (run_dir / SETTINGS).write_text(json.dumps(settings_file, indent=2) + "\n")
    summary = runner.run()
    runner.online.close()  # type: ignore[attr-defined]
    runner.env.close()
    if not world.is_main:
        return summary
    if args.videos > 0:
        write_videos(runner, experiment, args.videos)
    if args.plots:
        plot_results.write_plots(plot_results.group_runs([run_dir]), run_dir / "plots")
        print(f"plots in {run_dir / 'plots'}")
    plot_results.print_run(summary, title)
    return summary


if __name__ == "__main__":
    main(parse_args())
