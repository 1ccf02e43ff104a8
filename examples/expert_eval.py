"""The scripted expert on the learners' evaluation seeds: the Expert row of the paper's tables.

    .venv/bin/python examples/expert_eval.py --task pick_place --episodes 30
    .venv/bin/python examples/expert_eval.py --task microwave --split validation --out mw.json

Episode k resets with the k-th evaluation seed of the split (test 200000 + k, validation
100000 + k, the learners' own) and the expert acts until the episode ends; the success rate
and task durations go to a JSON file (read back instead of recomputed when it holds the same
settings). :mod:`drift_experiments.expert` is the code.
"""

import tyro

from drift_experiments.expert import ExpertSettings, evaluate_expert

if __name__ == "__main__":
    evaluate_expert(tyro.cli(ExpertSettings, description=__doc__.split("\n\n")[0]))
