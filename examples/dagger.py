"""DRIFT-DAgger and its baselines on an MVS task, headless, resumable.

    .venv/bin/python examples/dagger.py --algo drift-dagger --task pick_place --preset cpu
    .venv/bin/python examples/dagger.py --algo hg-dagger --preset cpu --seed 1
    .venv/bin/python examples/dagger.py --algo drift-dagger --decay linear --r-min 1/8
    .venv/bin/python examples/dagger.py --preset cpu-large --show-config
    torchrun --standalone --nproc_per_node=2 examples/dagger.py --preset cpu --device cpu

The same command is ``python -m drift_experiments``; ``--help`` lists every flag with the
chosen preset's value as its default.

What a run does, top to bottom (:func:`drift_experiments.experiment.run`):

1. Settings: ``--preset`` picks a configuration instance (:data:`drift_experiments.PRESETS`)
   and every other flag overrides one of its fields; the result is one
   :class:`drift_experiments.Settings`, checked before anything starts (the loop's own rules
   too: decay and tau, ranks, the gate, the seed bands).
2. Demonstrations: the scripted expert's successful episodes (``reset(seed=k)`` for k = 0,
   1, ...), collected once into ``OUT/demos/`` and reused by every run that asks for the same
   task, observations and count (or ``--demos-path PATH`` for an existing dataset).
3. The learner: the reference diffusion policy sized by the settings, predicting each chunk
   relative to the measured pose, with the gripper's measured opening hidden from it.
4. The loop (:class:`drift_policy.dagger.DaggerRunner`): offline bootstrapping, then online
   iterations (one rollout each, then training on everything), metrics in
   ``RUN/metrics.jsonl``, a checkpoint after every epoch and iteration.
5. At the end: ``RUN/summary.json`` (with each part's threads, load, git commit, package
   versions and processor), evaluation videos ``RUN/videos/*.mp4``, plots in ``RUN/plots/``
   and the run's figures on stdout.

Resuming: a run's folder, ``OUT/TASK-OBS-PRESET/VARIANT-sSEED``, names the algorithm and
every setting that differs from the preset (``drift-dagger-r_min=1of8-decay=linear-s0``), so
two variants never share a folder. Run the same command again after a crash or a kill and it
continues from the last complete epoch or iteration; for a finished run it prints the figures
(with ``--videos N`` it first films the finished policy from its checkpoint). The output
options (``--out``, ``--run-dir``, ``--threads``, ``--videos``, ``--plots``, ``--progress``)
are not part of the experiment and may differ between the parts of a resumed run. A folder
holding another experiment is refused, naming what differs; ``--fresh`` starts it over.

Seeds: demonstrations 0, 1, ...; online rollout j of seed s ``10_000 + 1_000 s + j``;
evaluations on the test seeds ``200_000 + k`` (reported) or, with ``--eval-split
validation``, ``100_000 + k`` (for every choice made while developing).

Several processes: under torchrun the run trains data-parallel (NCCL on CUDA, gloo on the
CPU). The preset's batch is the global batch and must divide by the number of processes.
Process 0 collects the demonstrations, rolls out, writes the run folder and prints; the run
folder must be visible to every process (one machine, or a shared filesystem).
"""

from drift_experiments.experiment import main

if __name__ == "__main__":
    main(prog="examples/dagger.py")
