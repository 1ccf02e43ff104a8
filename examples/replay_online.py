"""Two learners trained on the same online episodes: a finished run's rollouts replayed.

    .venv/bin/python examples/replay_online.py --source runs/pick_place-state-cpu/hg-dagger-s0 \
        --replay-out runs/replay/drift --algo drift-dagger --eval-split validation --evaluate

The learner (any dagger.py flags) bootstraps as its run would, then trains after each of the
source run's online episodes exactly as the loop trains after a rollout; per iteration it
records the training loss and the prequential loss (the acting policy's loss on the next
episode's expert labels before training on it, with fixed noise). Replaying a run to its own
learner gives back its online losses bit for bit. :mod:`drift_experiments.replay` is the code.
"""

from drift_experiments.replay import main

if __name__ == "__main__":
    main()
