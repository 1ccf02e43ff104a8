"""Environment step cost with each IK backend, against the bare physics of the same model.

    python benchmarks/env_speed.py            # under a minute
    python benchmarks/env_speed.py --rounds 3 --steps 100 --backends mink --profile
    python benchmarks/env_speed.py --compare-with ../old-checkout   # before / after a change
    python benchmarks/env_speed.py --task occluded   # another task (pick and place by default)

On one task (``--task``; pick and place by default, the only one ``--compare-with`` times),
for each observation configuration (state only, 96x96 pixels, 640x480 pixels) and each IK
backend (mink, and placo when its extra is installed) it times ``env.step`` (IK, 20 physics
steps, observation, success test) on a replay of a recorded expert episode, and the bare
physics of the same episode: the same model, the recorded servo targets, 20 ``mj_step`` calls
per control step. All are interleaved round by round (the machines are shared and noisy),
single-threaded and pinned to one CPU core; it prints medians over the rounds, the ratio of
the backends and the ratio to the bare physics. A breakdown shows where a state-only step's
time goes: the IK solve (QP iterations, collision rows), the physics, the observation and
rendering.

``--compare-with DIR`` times this checkout's ``drift_envs`` against the one in another
checkout ``DIR`` (a ``git worktree`` or an unpacked ``git archive`` of the baseline): two
worker processes, one per checkout, pinned to the same core, each replaying its own expert
episode; the rounds alternate between them (and which goes first), and it prints medians and
the median of the per-round ratios.
"""

from __future__ import annotations

import os

# One thread everywhere, set before numpy, MuJoCo or Mesa are loaded.
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "LP_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import drift_envs  # noqa: E402  (first: it picks the headless GL backend before MuJoCo loads)

# isort: split
import argparse  # noqa: E402
import importlib.util  # noqa: E402
import json  # noqa: E402
import statistics  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from collections.abc import Callable  # noqa: E402
from dataclasses import dataclass  # noqa: E402
from pathlib import Path  # noqa: E402

import gymnasium as gym  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from drift_envs.mvs_env import CONTROL_SUBSTEPS, MVSEnv  # noqa: E402
from drift_envs.tasks.pick_place import PickPlaceEnv  # noqa: E402

CONFIGS = {
    "state": {"obs_type": "state"},
    "pixels 96x96": {"obs_type": "pixels_agent_pos", "width": 96, "height": 96},
    "pixels 640x480": {"obs_type": "pixels_agent_pos", "width": 640, "height": 480},
}
# The targets, in steps per second, per task (those without a goal are timed all the same).
GOALS = {
    "pick_place": {"state": 500.0, "pixels 96x96": 200.0},
    "occluded": {"pixels 96x96": 150.0},
}


BACKENDS = ("mink", "placo")
REPO = Path(__file__).resolve().parents[1]
ANSWER = "ENV_SPEED "  # prefix of a worker's answers (anything else on its stdout is skipped)


@dataclass
class Args:
    rounds: int = 7
    steps: int = 150
    profile: bool = False
    backends: tuple[str, ...] = BACKENDS
    compare_with: str | None = None  # another checkout to time against, round by round
    task: str = "pick_place"  # a key of drift_envs.TASKS (--compare-with: pick_place only)


def available_backends(wanted: tuple[str, ...]) -> tuple[str, ...]:
    """The wanted backends whose packages are installed (placo is an optional extra)."""
    missing = [b for b in wanted if b == "placo" and importlib.util.find_spec("placo") is None]
    for backend in missing:
        print(f'{backend}: not installed (pip install "drift-mvs[placo]"), left out')
    return tuple(b for b in wanted if b not in missing)


def pin_to_one_core() -> int:
    core = min(os.sched_getaffinity(0))
    os.sched_setaffinity(0, {core})
    return core


def make_env(task: str, **kwargs: object) -> MVSEnv:
    """The task's environment itself (no wrappers: the replays reset it themselves)."""
    return gym.make(drift_envs.TASKS[task], disable_env_checker=True, **kwargs).unwrapped


def record_expert_episode(
    seed: int = 0, task: str = "pick_place"
) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """One expert episode's actions (reduced_ee) and the servo targets they produced."""
    env = make_env(task, obs_type="state")
    expert = drift_envs.make_expert(env)
    env.reset(seed=seed)
    actions, controls = [], []
    for _ in range(500):
        actions.append(expert.act())
        _, _, terminated, truncated, _ = env.step(actions[-1])
        controls.append(env.data.ctrl.copy())
        if terminated or truncated:
            break
    env.close()
    return actions, controls


class Replay:
    """Steps an env through the recorded actions, resetting (untimed) at the episode's end."""

    def __init__(self, env: MVSEnv, actions: list[np.ndarray]):
        self.env, self.actions, self.index = env, actions, 0
        env.reset(seed=0)

    def time_steps(self, n: int) -> float:
        total = 0.0
        for _ in range(n):
            if self.index == len(self.actions):
                self.env.reset(seed=0)
                self.index = 0
            action = self.actions[self.index]
            self.index += 1
            start = time.perf_counter()
            self.env.step(action)
            total += time.perf_counter() - start
        return total / n


class BarePhysics:
    """The same episode without the env: the recorded servo targets, 20 mj_step each."""

    def __init__(self, env: MVSEnv, controls: list[np.ndarray]):
        self.model, self.controls, self.index = env.model, controls, 0
        env.reset(seed=0)
        self.start = mujoco.MjData(env.model)
        mujoco.mj_copyData(self.start, env.model, env.data)
        self.data = mujoco.MjData(env.model)
        mujoco.mj_copyData(self.data, env.model, self.start)

    def time_steps(self, n: int) -> float:
        total = 0.0
        for _ in range(n):
            if self.index == len(self.controls):
                mujoco.mj_copyData(self.data, self.model, self.start)
                self.index = 0
            start = time.perf_counter()
            self.data.ctrl[:] = self.controls[self.index]
            mujoco.mj_step(self.model, self.data, nstep=CONTROL_SUBSTEPS)
            total += time.perf_counter() - start
            self.index += 1
        return total / n


def breakdown(actions: list[np.ndarray], steps: int, backend: str, task: str) -> None:
    """Where a state-only step's time goes, measured piece by piece on the same replay."""
    env = make_env(task, obs_type="state", ik_backend=backend)
    env.reset(seed=0)
    ik = env.ik
    rows = [0]
    counted = [0]
    kinematics_calls = [0]
    real_kinematics = mujoco.mj_kinematics

    def kinematics(m, d):
        kinematics_calls[0] += 1
        real_kinematics(m, d)

    t_ik = t_phys = t_obs = 0.0
    n = min(steps, len(actions))
    if backend == "mink":  # count the active collision rows per QP
        limit_class = type(ik._collision_limits[0])
        original = limit_class.compute_qp_inequalities

        def counting(self, configuration, dt):
            constraint = original(self, configuration, dt)
            rows[0] += 0 if constraint.G is None else constraint.G.shape[0]
            return constraint

        limit_class.compute_qp_inequalities = counting
    mujoco.mj_kinematics = kinematics
    try:
        for action in actions[:n]:
            physical = env.action_layout.to_physical(np.clip(action, -1, 1))
            start = time.perf_counter()
            env._apply(physical)
            t_ik += time.perf_counter() - start
            start = time.perf_counter()
            mujoco.mj_step(env.model, env.data, nstep=CONTROL_SUBSTEPS)
            t_phys += time.perf_counter() - start
            start = time.perf_counter()
            env._check_simulation()
            real_kinematics(env.model, env.data)
            mujoco.mj_camlight(env.model, env.data)
            env.task.is_success(env.model, env.data)
            env._observation()
            t_obs += time.perf_counter() - start
            counted[0] += 1
    finally:
        if backend == "mink":
            limit_class.compute_qp_inequalities = original
        mujoco.mj_kinematics = real_kinematics
    print(f"\nbreakdown of a state-only step with {backend} ({n} replayed expert steps, one run):")
    print(f"  IK (action -> servo targets): {1e3 * t_ik / n:.3f} ms")
    if backend == "mink":
        print(f"    QP iterations per step: {ik.iterations}; {env.robot_model.nv} variables")
        pairs = sum(len(limit.pairs) for limit in ik._collision_limits)
        print(
            f"    collision pairs: {pairs} candidate, {rows[0] / max(counted[0], 1):.1f} active"
            f" rows per step (the rest culled by bounding spheres)"
        )
        print(f"    mj_kinematics calls per step inside the IK: {kinematics_calls[0] / n:.1f}")
    else:
        print(
            f"    QP iterations per step: {ik.iterations}; {ik.solver.N} variables (the fixed"
            " free-flyer base and the fingers held by equalities)"
        )
        print(f"    collision pairs: {ik.collision_pairs}, all measured by coal every QP")
    print(f"  physics (20 x mj_step):        {1e3 * t_phys / n:.3f} ms")
    print(f"  checks + observation:          {1e3 * t_obs / n:.3f} ms")
    env.close()


def _mean_ms(call: Callable[[], object], calls: int = 50) -> float:
    """The mean time of ``call`` over ``calls`` calls after one untimed warm-up call, in ms."""
    call()
    start = time.perf_counter()
    for _ in range(calls):
        call()
    return 1e3 * (time.perf_counter() - start) / calls


def render_costs(task: str) -> None:
    """The viewpoint render alone, and the segmentation pass of the visibility counts (part
    of every pixel step's info), at both sizes."""
    for width, height in ((96, 96), (640, 480)):
        pix = make_env(task, width=width, height=height)
        pix.reset(seed=0)
        print(f"  render {width}x{height} viewpoint: {_mean_ms(pix.render_viewpoint):.3f} ms")
        ms = _mean_ms(pix.visible_pixels)
        print(f"  visibility counts {width}x{height} (segmentation pass): {ms:.3f} ms")
        pix.close()


def main(args: Args) -> dict[str, dict[str, float]]:
    core = pin_to_one_core()
    backends = available_backends(args.backends)
    print(f"pinned to CPU core {core}; {args.rounds} interleaved rounds of {args.steps} steps"
          f" ({args.task})")  # fmt: skip
    actions, controls = record_expert_episode(task=args.task)
    replays = {
        (name, backend): Replay(make_env(args.task, ik_backend=backend, **kw), actions)
        for name, kw in CONFIGS.items()
        for backend in backends
    }
    bare = {name: BarePhysics(replays[name, backends[0]].env, controls) for name in CONFIGS}
    env_ms: dict[tuple[str, str], list[float]] = {key: [] for key in replays}
    bare_ms: dict[str, list[float]] = {name: [] for name in CONFIGS}
    for replay in replays.values():  # warm-up: first renders, caches
        replay.time_steps(10)
    for _ in range(args.rounds):
        for name in CONFIGS:
            for backend in backends:
                env_ms[name, backend].append(1e3 * replays[name, backend].time_steps(args.steps))
            bare_ms[name].append(1e3 * bare[name].time_steps(args.steps))

    results = {}
    header = f"\n{'observation':<16}"
    for backend in backends:
        header += f"{backend + ' ms':>10}{'steps/s':>9}"
    if len(backends) == 2:
        header += f"{backends[1] + '/' + backends[0]:>12}"
    print(header + f"{'bare ms':>9}{'ratio':>8}{'goal':>12}")
    for name in CONFIGS:
        line = f"{name:<16}"
        bare_median = statistics.median(bare_ms[name])
        for backend in backends:
            ms = statistics.median(env_ms[name, backend])
            ratio = statistics.median(
                e / b for e, b in zip(env_ms[name, backend], bare_ms[name], strict=True)
            )
            results[f"{name} {backend}"] = {"ms": ms, "bare_ms": bare_median, "ratio": ratio}
            line += f"{ms:10.3f}{1e3 / ms:9.0f}"
        if len(backends) == 2:
            between = statistics.median(
                p / m
                for p, m in zip(env_ms[name, backends[1]], env_ms[name, backends[0]], strict=True)
            )
            line += f"{between:11.2f}x"
        worst = max(statistics.median(env_ms[name, backend]) for backend in backends)
        ratio = max(results[f"{name} {backend}"]["ratio"] for backend in backends)
        goal = GOALS.get(args.task, {}).get(name)
        verdict = (
            "" if goal is None else f"{goal:.0f}/s {'met' if 1e3 / worst >= goal else 'MISSED'}"
        )
        print(line + f"{bare_median:9.3f}{ratio:7.1f}x{verdict:>12}")
    print(
        "(ms/step and bare ms: medians over rounds; ratios: medians of per-round ratios; the"
        " bare-physics ratio and the goal are for the slower backend)"
    )
    for replay in replays.values():
        replay.env.close()
    for backend in backends:
        breakdown(actions, args.steps, backend, args.task)
    render_costs(args.task)
    if args.profile:
        import cProfile
        import pstats

        for backend in backends:
            replay = Replay(make_env(args.task, obs_type="state", ik_backend=backend), actions)
            profiler = cProfile.Profile()
            profiler.runcall(replay.time_steps, args.steps)
            print(f"\nprofile with {backend}:")
            pstats.Stats(profiler).sort_stats("tottime").print_stats(15)
    return results


def serve() -> None:
    """A worker of :func:`compare`: replays of this process's ``drift_envs`` (whichever
    checkout ``PYTHONPATH`` points at), timed on request (one JSON line in, one out)."""
    actions, _ = record_expert_episode()
    replays: dict[tuple[str, str], Replay] = {}
    print(ANSWER + json.dumps({"drift_envs": drift_envs.__file__}), flush=True)
    for line in sys.stdin:
        request = json.loads(line)
        key = (request["config"], request["backend"])
        if key not in replays:
            env = PickPlaceEnv(ik_backend=key[1], **CONFIGS[key[0]])
            replays[key] = Replay(env, actions)
            replays[key].time_steps(10)  # warm-up: first renders, caches
        ms = 1e3 * replays[key].time_steps(request["steps"])
        print(ANSWER + json.dumps({"ms": ms}), flush=True)


class Worker:
    """A :func:`serve` process running the ``drift_envs`` of the checkout ``tree``."""

    def __init__(self, tree: Path):
        if not (tree / "drift_envs" / "__init__.py").is_file():
            raise SystemExit(f"{tree} is not a checkout of this repository (no drift_envs)")
        environ = dict(os.environ, PYTHONPATH=str(tree))
        self.process = subprocess.Popen(
            [sys.executable, __file__, "--serve"],
            cwd=tree,
            env=environ,
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
        )
        self.package = self._answer()["drift_envs"]

    def _answer(self) -> dict:
        assert self.process.stdout is not None
        for line in self.process.stdout:
            if line.startswith(ANSWER):
                return json.loads(line[len(ANSWER) :])
        raise RuntimeError(f"benchmark worker exited ({self.process.wait()})")

    def time(self, config: str, backend: str, steps: int) -> float:
        assert self.process.stdin is not None
        request = {"config": config, "backend": backend, "steps": steps}
        self.process.stdin.write(json.dumps(request) + "\n")
        self.process.stdin.flush()
        return self._answer()["ms"]

    def close(self) -> None:
        assert self.process.stdin is not None
        self.process.stdin.close()
        self.process.wait(timeout=60)


def compare(args: Args) -> dict[str, dict[str, float]]:
    """This checkout against ``args.compare_with``, interleaved round by round."""
    assert args.compare_with is not None
    core = pin_to_one_core()  # the workers inherit the affinity: both on this core
    backends = available_backends(args.backends)
    workers = {"this": Worker(REPO), "other": Worker(Path(args.compare_with).resolve())}
    print(f"pinned to CPU core {core}; {args.rounds} interleaved rounds of {args.steps} steps")
    for name, worker in workers.items():
        print(f"  {name}: {worker.package}")
    times: dict[tuple[str, str, str], list[float]] = {}
    for round_index in range(args.rounds):
        order = list(workers) if round_index % 2 == 0 else list(workers)[::-1]
        for config in CONFIGS:
            for backend in backends:
                for name in order:
                    ms = workers[name].time(config, backend, args.steps)
                    times.setdefault((name, config, backend), []).append(ms)
    for worker in workers.values():
        worker.close()
    results = {}
    print(f"\n{'observation':<16}{'backend':>8}{'this ms':>10}{'other ms':>10}{'this/other':>12}")
    for config in CONFIGS:
        for backend in backends:
            this, other = times["this", config, backend], times["other", config, backend]
            ratio = statistics.median(a / b for a, b in zip(this, other, strict=True))
            results[f"{config} {backend}"] = {
                "this_ms": statistics.median(this),
                "other_ms": statistics.median(other),
                "ratio": ratio,
            }
            print(
                f"{config:<16}{backend:>8}{statistics.median(this):10.3f}"
                f"{statistics.median(other):10.3f}{ratio:11.2f}x"
            )
    print("(medians over rounds; the ratio is the median of the per-round ratios)")
    return results


def parse_args(argv: list[str] | None = None) -> Args:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=Args.rounds)
    parser.add_argument("--steps", type=int, default=Args.steps)
    parser.add_argument("--profile", action="store_true")
    parser.add_argument("--backends", nargs="+", choices=BACKENDS, default=list(BACKENDS))
    parser.add_argument(
        "--compare-with",
        metavar="DIR",
        default=None,
        help="another checkout of this repository to time against, round by round",
    )
    parser.add_argument("--task", choices=sorted(drift_envs.TASKS), default=Args.task)
    ns = parser.parse_args(argv)
    if ns.compare_with and ns.task != "pick_place":
        parser.error(f"--compare-with times pick_place only, got --task {ns.task}")
    return Args(ns.rounds, ns.steps, ns.profile, tuple(ns.backends), ns.compare_with, ns.task)


if __name__ == "__main__":
    if sys.argv[1:] == ["--serve"]:
        serve()
    else:
        arguments = parse_args()
        if arguments.compare_with:
            compare(arguments)
        else:
            main(arguments)
