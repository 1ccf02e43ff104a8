"""The settings of a DAgger run: the command line (tyro) from a preset instance, every flag
reaching the loop's config and the run's folder name, the checks made once before anything
starts, --show-config per preset, and help text for every option of every script."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
import typing
import warnings
from fractions import Fraction
from pathlib import Path

import pytest
import tyro

import drift_envs
from drift_experiments import PRESETS, Output, RunConfig, Settings, build, presets, settings, tasks
from drift_experiments.experiment import check, show_config
from drift_experiments.settings import parse_settings
from drift_policy.dagger import ALGORITHMS

REPOSITORY = Path(__file__).resolve().parents[2]


def test_flags_reach_the_config_and_the_run_name():
    argv = [
        "--preset=cpu", "--decay=exponential", "--tau=0.1", "--r-min=1/8", "--demos=7",
        "--gate-cos=0.95", "--gate-distance=0.2", "--gate-on=motions", "--takeover-steps=24",
        "--eval-split=validation", "--offline-epochs=3", "--online-iterations=4",
        "--online-epochs=0.5", "--eval-episodes=6", "--down-dims", "64", "128",
    ]  # fmt: skip
    s = parse_settings(argv)
    assert s.config.r_min == Fraction(1, 8) and s.config.demos == 7
    assert s.config.down_dims == (64, 128) and s.eval_split == "validation"
    config = build.dagger_config(s, r_max=128, cos_threshold=0.95)
    assert (config.decay, config.tau, config.r_min, config.takeover_steps) == (
        "exponential", 0.1, 16, 24,
    )  # fmt: skip
    assert config.gate.cos_threshold == 0.95 and config.gate.distance_threshold == 0.2
    assert config.gate_reference == "agent_pos" and config.eval_split == "validation"
    assert (config.offline_epochs, config.online_iterations, config.online_epochs) == (3, 4, 0.5)
    assert config.eval_episodes == 6 and config.batch_size == 64  # the preset's
    assert s.variant_name() == (
        "drift-dagger-demos=7-down_dims=64x128-offline_epochs=3-online_iterations=4-r_min=1of8-"
        "online_epochs=0.5-decay=exponential-tau=0.1-gate_cos=0.95-gate_distance=0.2-"
        "gate_on=motions-takeover_steps=24-eval_episodes=6-eval_split=validation"
    )
    # A flag that repeats the preset's value changes nothing; two decays never share a folder.
    # drift-dagger's default decay is none (full rank offline, r_min at the switch).
    same = parse_settings(["--preset=cpu", "--decay=none", "--r-min=16"])
    assert same.run_folder() == parse_settings(["--preset=cpu"]).run_folder()
    assert same.experiment() == parse_settings(["--preset=cpu"]).experiment()
    paper_rr = parse_settings(["--preset=cpu", "--decay=sigmoid"]).run_folder()
    assert paper_rr.name == "drift-dagger-decay=sigmoid-s0"
    # The others record the paper's sigmoid, as every run before that default did.
    lr = parse_settings(["--algo=drift-dagger-lora-sched", "--decay=sigmoid"])
    assert lr.run_folder().name == "drift-dagger-lora-sched-s0"
    assert lr.experiment()["settings"]["decay"] == "sigmoid"
    decays = ["linear", "cosine", "sigmoid", "exponential", "none"]
    assert len({parse_settings([f"--decay={d}"]).run_folder() for d in decays}) == 5
    # --decay none is "no schedule", not "not set"; None turns the distance test off.
    off = parse_settings(["--decay=none", "--tau=None", "--gate-distance=None"])
    assert off.config.decay == "none" and off.config.gate_distance is None
    assert build.dagger_config(off, 128, 0.9).gate.distance_threshold is None
    warm = parse_settings(["--lr-warmup-steps=500"])
    assert build.dagger_config(warm, 128, 0.9).lr_warmup_steps == 500
    assert warm.run_folder().name == "drift-dagger-lr_warmup_steps=500-s0"
    # Output options are not settings: the run folder does not change with them.
    shown = parse_settings(["--no-plots", "--videos=0", "--threads=1", "--no-progress"])
    assert shown.run_folder() == parse_settings([]).run_folder()
    assert shown.output == Output(videos=0, plots=False, progress=False, threads=1)
    # The preset is the instance the flags start from, per task where the preset says so.
    paper_microwave = parse_settings(["--preset", "paper", "--task", "microwave"])
    assert (paper_microwave.config.demos, paper_microwave.config.offline_epochs) == (75, 35)
    assert paper_microwave.variant_name() == "drift-dagger"


@pytest.mark.parametrize(
    "argv",
    [["--r-min=3/2"], ["--r-min=0"], ["--preset=cpu-huge"], ["--decay=step"], ["--demos=0"],
     ["--videos=-1"], ["--algo=dagger"], ["--crop=200"], ["--lr-warmup-steps=-1"]],
)  # fmt: skip
def test_bad_flags_exit_naming_the_flag(argv, capsys):
    with pytest.raises(SystemExit) as info:
        parse_settings(argv)
    said = capsys.readouterr().err + str(info.value.code)
    name = argv[0].split("=")[0].removeprefix("--")
    assert name in said or name.replace("-", "_") in said, said


def test_the_loops_rules_are_checked_once_before_anything_starts(tmp_path):
    """decay and tau, the seed bands: refused by check(), which run() calls first."""
    no_tau = Settings(config=dataclasses.replace(PRESETS["smoke"], decay="exponential", tau=None))
    with pytest.raises(ValueError, match="tau"):
        check(no_tau)
    above = Settings(preset="smoke", config=dataclasses.replace(PRESETS["smoke"], r_min=65))
    with pytest.raises(ValueError, match="r_min=65 is above r_max=64"):
        check(above)
    crowded = Settings(config=dataclasses.replace(PRESETS["smoke"], online_iterations=1000))
    with pytest.raises(ValueError, match="online_iterations must be an int in"):
        check(crowded)
    assert check(Settings(preset="smoke", config=PRESETS["smoke"])).r_min == 8


def test_presets_are_checked_when_defined():
    cpu = PRESETS["cpu"]
    with pytest.raises(TypeError, match="decya"):
        RunConfig(**{**dataclasses.asdict(cpu), "decya": "linear"})  # misspelt
    with pytest.raises(TypeError, match="decay"):
        dataclasses.replace(cpu, decay="step")
    with pytest.raises(TypeError, match="down_dims"):
        dataclasses.replace(cpu, down_dims=[32, 64])
    with pytest.raises(ValueError, match="r_min"):
        dataclasses.replace(cpu, r_min=Fraction(3, 2))
    with pytest.raises(ValueError, match="crop"):
        dataclasses.replace(cpu, crop=97)
    with pytest.raises(TypeError, match="seed"):
        Settings(seed="0")  # type: ignore[arg-type]


@pytest.mark.parametrize(
    ("preset", "r_max", "r_min"),
    [("smoke", 64, 8), ("demo", 128, 16), ("cpu", 128, 16), ("cpu-large", 512, 64),
     ("cpu-pixels", 128, 16), ("paper", 2048, 256)],
)  # fmt: skip
def test_show_config_prints_the_resolved_configuration(preset, r_max, r_min):
    shown = show_config(parse_settings([f"--preset={preset}", "--show-config", "--seed=2"]))
    config = settings.as_json(PRESETS[preset])
    # drift-dagger's own decay (none: full rank offline), where the preset names none.
    config["decay"] = config["decay"] or "none"
    assert (config["decay"] == "sigmoid") == (preset == "paper")
    assert shown["experiment"]["settings"] == config and shown["experiment"]["seed"] == 2
    assert shown["r_max"] == r_max and shown["dagger_config"]["r_min"] == r_min
    loop = shown["dagger_config"]
    assert loop["offline_epochs"] == config["offline_epochs"] and loop["seed"] == 2
    if config["gate_mode"] == "paper":  # the rule needs the demonstrations: said, not run
        assert loop["gate"]["cos_threshold"].startswith("paper rule")
    else:
        assert loop["gate"]["cos_threshold"] == config["gate_cos"]
    assert shown["run_dir"] == f"runs/pick_place-{config['obs']}-{preset}/drift-dagger-s2"


def test_show_config_from_the_command_line_prints_json():
    done = subprocess.run(
        [sys.executable, "-m", "drift_experiments", "--preset=smoke", "--show-config"],
        capture_output=True, text=True, cwd=REPOSITORY,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    assert json.loads(done.stdout)["variant"] == "drift-dagger"


def test_the_written_choices_match_the_libraries():
    assert set(typing.get_args(settings.Algo)) == set(ALGORITHMS)
    for name, algorithm in ALGORITHMS.items():
        assert settings.default_decay(name) == algorithm.default_decay, name
    assert list(typing.get_args(settings.Task)) == list(tasks.TASKS)
    assert tuple(drift_envs.TASKS) == tasks.MVS_TASKS  # robosuite_drift.TASKS: tests/robosuite
    assert list(typing.get_args(settings.PresetName)) == list(PRESETS)
    for name in typing.get_args(presets.Obs):
        assert name in drift_envs.mvs_env.OBS_TYPES


def _cli_classes():
    from drift_experiments import camera_usage, dlr_study, expert, sweep

    sys.path.insert(0, str(REPOSITORY / "examples"))
    try:
        import collect_demos
        import demo
        import paired_test
        import plot_results
    finally:
        sys.path.remove(str(REPOSITORY / "examples"))
    return [
        Settings, sweep.SweepSettings, expert.ExpertSettings, camera_usage.CameraUsageSettings,
        dlr_study.DlrStudySettings, collect_demos.Args, plot_results.Args, demo.Args,
        paired_test.Args,
    ]  # fmt: skip


@pytest.mark.parametrize("cls", _cli_classes(), ids=lambda cls: cls.__qualname__)
def test_every_option_has_help_text_and_its_default(cls):
    with warnings.catch_warnings():  # tyro's argparse view of the command line
        warnings.simplefilter("ignore", DeprecationWarning)
        parser = tyro.extras.get_parser(cls)
    actions = [a for a in parser._actions if a.dest != "help"]
    assert actions
    for action in actions:
        text = (action.help or "").split("(default")[0]
        assert len(text.strip()) > 15, (action.dest, action.help)
        if action.option_strings:  # options show their default; positionals have none
            assert "(default: " in action.help or "(required)" in action.help, action.dest
    if cls is Settings:
        flags = {o for a in actions for o in a.option_strings}
        fields = [*dataclasses.fields(Settings), *dataclasses.fields(RunConfig)]
        fields += dataclasses.fields(Output)
        for field in fields:
            if field.name not in ("config", "output"):
                assert "--" + field.name.replace("_", "-") in flags, field.name


def test_help_answers_without_importing_torch_or_mujoco():
    code = (
        "import sys, contextlib, io\n"
        "from drift_experiments.experiment import main\n"
        "with contextlib.redirect_stdout(io.StringIO()) as out:\n"
        "    try:\n        main(['--help'])\n    except SystemExit:\n        pass\n"
        "heavy = ('torch', 'mujoco', 'gymnasium', 'drift_policy', 'drift_envs', 'matplotlib')\n"
        "print('--r-min' in out.getvalue(), sorted(m for m in heavy if m in sys.modules))\n"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "True []"
    script = subprocess.run(
        [sys.executable, str(REPOSITORY / "examples" / "dagger.py"), "--help"],
        capture_output=True, text=True,
    )  # fmt: skip
    assert script.returncode == 0 and "--r-min" in script.stdout


def test_rank_fractions_parse_and_resolve():
    assert presets.parse_rank("16") == 16 and presets.parse_rank("1/8") == Fraction(1, 8)
    for bad in ("0", "3/2", "1.5", "x", "1/0"):
        with pytest.raises(ValueError, match="rank"):
            presets.parse_rank(bad)
    assert presets.resolve_rank(Fraction(1, 8), 512) == 64 and presets.resolve_rank(16, 512) == 16
    assert presets.resolve_rank(Fraction(1, 1000), 64) == 1


def test_refused_settings_stop_the_command_before_anything_starts(tmp_path):
    done = subprocess.run(
        [sys.executable, "-m", "drift_experiments", "--preset=smoke", "--r-min=65",
         f"--out={tmp_path}"],
        capture_output=True, text=True, cwd=REPOSITORY,
    )  # fmt: skip
    assert done.returncode != 0 and "Traceback" not in done.stderr
    assert "the settings are refused: r_min=65 is above r_max=64" in done.stderr
    assert not any(tmp_path.iterdir())  # no demonstrations collected, no run folder


def test_robosuite_tasks_refuse_the_fixed_camera_control():
    config = dataclasses.replace(presets.preset_for("smoke", "lift"), camera="fixed")
    with pytest.raises(ValueError, match="has a fixed camera already"):
        check(Settings(task="lift", preset="smoke", config=config))


def test_a_robosuite_task_without_robosuite_says_how_to_build_its_environment():
    import importlib.util

    if importlib.util.find_spec("robosuite_drift") is not None:
        pytest.skip("robosuite_drift is installed here (.venv-robosuite)")
    with pytest.raises(ImportError, match="make venv-robosuite"):
        tasks.env_id("can")
    with pytest.raises(ValueError, match="no task 'stack'"):
        tasks.is_robosuite("stack")
