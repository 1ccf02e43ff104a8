"""Deterministic synthetic episodes for the dataset tests, and a writer that never stops.

``python -m tests.data.synthetic PATH`` appends synthetic episodes to the dataset at PATH
forever, printing ``committed N`` after each append; the kill test stops it with SIGKILL.
"""

from __future__ import annotations

import sys

import numpy as np

from drift_envs.data import Episode, EpisodeDataset

ENV_ID = "DriftMVS-PickPlace-v0"


def synthetic_episode(
    index: int, image_size: tuple[int, int] = (80, 80), steps: int = 0, infos: bool = False
) -> Episode:
    """Episode ``index``: random but reproducible content of every stored kind (the
    visibility counts of ``infos`` only when asked, as a dataset recorded without them)."""
    rng = np.random.default_rng(index)
    steps = steps or 150 + 17 * (index % 5)
    episode = Episode(
        observations={
            "agent_pos": rng.normal(size=(steps, 10)).astype(np.float32),
            "environment_state": rng.normal(size=(steps, 7)).astype(np.float32),
            "pixels/viewpoint": rng.integers(0, 256, (steps, *image_size, 3), dtype=np.uint8),
        },
        actions=rng.uniform(-1, 1, (steps, 10)).astype(np.float32),
        rewards=rng.normal(size=steps),
        is_expert_label=rng.random(steps) < 0.7,
        success=bool(index % 3),
        attrs={"seed": index, "source": {"kind": "synthetic", "tags": [index, "x"]}},
    )
    if infos:
        episode.infos = {
            "object_pixels": rng.integers(0, 200, steps),
            "target_pixels": rng.integers(0, 9216, steps),
        }
    return episode


def assert_episode_equal(got: Episode, want: Episode) -> None:
    """Exactly equal: values, dtypes, shapes, flags and attributes."""
    assert got.observations.keys() == want.observations.keys()
    pairs = [(got.observations[k], want.observations[k]) for k in want.observations]
    pairs += [(got.actions, want.actions), (got.rewards, want.rewards)]
    pairs += [(got.is_expert_label, want.is_expert_label)]
    assert got.infos.keys() == want.infos.keys()
    pairs += [(got.infos[k], want.infos[k]) for k in want.infos]
    for a, b in pairs:
        assert a.dtype == b.dtype and a.shape == b.shape
        np.testing.assert_array_equal(a, b)
    assert got.success == want.success
    for key, value in want.attrs.items():
        assert got.attrs[key] == value


def append_forever(path: str) -> None:
    dataset = EpisodeDataset.open(path, mode="a")
    _report(f"ready {len(dataset)}")
    while True:
        dataset.append(synthetic_episode(len(dataset)))
        _report(f"committed {len(dataset)}")


def _report(line: str) -> None:
    """One line in one write, so a SIGKILL never leaves half of it (``print`` issues one write
    per argument when Python runs unbuffered, as under ``PYTHONUNBUFFERED=1``)."""
    sys.stdout.buffer.write(f"{line}\n".encode())
    sys.stdout.buffer.flush()


if __name__ == "__main__":
    append_forever(sys.argv[1])
