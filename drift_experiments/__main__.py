"""``python -m drift_experiments [FLAGS]``: one DAgger run (``--help`` lists the flags)."""

from drift_experiments.experiment import main

if __name__ == "__main__":
    main(prog="python -m drift_experiments")
