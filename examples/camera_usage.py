"""What the camera arm does: how far the measured camera moves under the learner's control and
under the expert's, from the recorded episodes of a run (and its demonstrations).

    .venv/bin/python examples/camera_usage.py runs/pick_place-state-cpu/hg-dagger-s0
    .venv/bin/python examples/camera_usage.py RUN --demos runs/demos/NAME.zarr --json out.json

Per controller: camera travel per 100 steps (m), the mean distance of the camera from where it
started the episode (m), the share of steps where it moved more than 1 mm, the gate's
per-episode statistics and, where the data recorded what the camera showed (pixel
observations), the share of steps with the object and with the target in view and their mean
pixel counts. :mod:`drift_experiments.camera_usage` is the code.
"""

import tyro

from drift_experiments.camera_usage import CameraUsageSettings, camera_usage

if __name__ == "__main__":
    camera_usage(tyro.cli(CameraUsageSettings, description=__doc__.split("\n\n")[0]))
