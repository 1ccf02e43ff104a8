"""The zarr episode dataset: exact round trips, validation, atomic appends under SIGKILL, lazy
reads."""

from __future__ import annotations

import json
import re
import signal
import subprocess
import sys
import time
import tracemalloc
from pathlib import Path

import numpy as np
import pytest
import zarr

from drift_envs.data import Episode, EpisodeDataset
from drift_envs.errors import DatasetError, InvalidArgumentError
from tests.data.synthetic import ENV_ID, assert_episode_equal, synthetic_episode

REPO = Path(__file__).resolve().parents[2]


def _make(path: Path, episodes: list[Episode], **kwargs) -> None:
    with EpisodeDataset.create(path, env_id=ENV_ID, **kwargs) as dataset:
        for i, episode in enumerate(episodes):
            assert dataset.append(episode) == i


def _groups(path: Path) -> set[str]:
    folder = path / "episodes"
    return {p.name for p in folder.iterdir() if p.is_dir()} if folder.is_dir() else set()


def test_round_trip_is_exact(tmp_path):
    path = tmp_path / "demos.zarr"
    episodes = [synthetic_episode(i, image_size=(20, 24), steps=37 + i) for i in range(3)]
    kwargs = {"obs_type": "pixels_agent_pos", "width": 24, "height": 20}
    _make(path, episodes, env_kwargs=kwargs, metadata={"failed_episodes": "kept"})

    dataset = EpisodeDataset.open(path)
    assert len(dataset) == 3 and not dataset.writable
    assert dataset.env_id == ENV_ID and dataset.env_kwargs == kwargs
    assert dataset.metadata == {"failed_episodes": "kept"}
    np.testing.assert_array_equal(dataset.lengths, [37, 38, 39])
    np.testing.assert_array_equal(dataset.episode_ends, [37, 75, 114])
    np.testing.assert_array_equal(dataset.successes, [e.success for e in episodes])
    counts = [int(e.is_expert_label.sum()) for e in episodes]
    np.testing.assert_array_equal(dataset.expert_label_counts, counts)
    image_spec = dataset.schema["observations/pixels/viewpoint"]
    assert image_spec == {"shape": [20, 24, 3], "dtype": "uint8"}
    for reader, episode in zip(dataset, episodes, strict=True):
        assert_episode_equal(reader.load(), episode)
    # Slices across the 16-step image chunks, negative indices, whole-dataset arrays.
    np.testing.assert_array_equal(
        dataset.read(-1, "observations/pixels/viewpoint", 14, 33),
        episodes[2].observations["pixels/viewpoint"][14:33],
    )
    np.testing.assert_array_equal(
        dataset[1].observation("agent_pos", 5, 7), episodes[1].observations["agent_pos"][5:7]
    )
    np.testing.assert_array_equal(
        dataset.concatenate("actions"), np.concatenate([e.actions for e in episodes])
    )
    # The index is the root group's zarr attributes: plain zarr sees it too.
    index = zarr.open_group(path, mode="r").attrs["drift_dataset"]
    assert [e["length"] for e in index["episodes"]] == [37, 38, 39]
    with pytest.raises(IndexError):
        dataset[3]
    with pytest.raises(InvalidArgumentError, match="no array 'observations/depth'"):
        dataset[0].read("observations/depth")


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda e: e.actions.__setitem__((3, 2), np.nan), "'actions' has non-finite"),
        (lambda e: setattr(e, "rewards", e.rewards[:-1]), "'rewards' must have 20 steps"),
        (lambda e: setattr(e, "is_expert_label", e.is_expert_label.astype(int)), "must be bool"),
        (lambda e: setattr(e, "attrs", {"when": object()}), "JSON-serialisable"),
        (lambda e: setattr(e, "actions", e.actions[:0]), "no steps"),
        (lambda e: setattr(e, "observations", {}), "no observations"),
        (lambda e: e.infos.__setitem__("object_pixels", np.ones(19)), "'info/object_pixels' must"),
        (
            lambda e: e.infos.__setitem__("object_pixels", np.ones((20, 2))),
            r"must have shape \(T,\)",
        ),
        (
            lambda e: e.infos.__setitem__("seen", np.array(["x"] * 20)),
            "'info/seen' must be numeric",
        ),
        (lambda e: e.infos.__setitem__("seen", np.full(20, np.inf)), "'info/seen' has non-finite"),
        (lambda e: e.infos.__setitem__("a/b", np.ones(20)), "infos keys must be non-empty names"),
        (lambda e: e.infos.pop("target_pixels"), r"'info/target_pixels' is None in the episode"),
        (
            lambda e: e.observations.__setitem__("pixels/viewpoint", np.zeros((20, 9, 9, 3), "u1")),
            r"'observations/pixels/viewpoint' is \{'shape': \[9, 9, 3\]",
        ),
    ],
)
def test_bad_episodes_are_rejected_and_leave_the_dataset_as_it_was(tmp_path, change, message):
    path = tmp_path / "demos.zarr"
    _make(path, [synthetic_episode(0, image_size=(8, 8), steps=20, infos=True)])
    bad = synthetic_episode(1, image_size=(8, 8), steps=20, infos=True)
    change(bad)
    with EpisodeDataset.open(path, mode="a") as dataset:
        with pytest.raises(InvalidArgumentError, match=message):
            dataset.append(bad)
        assert len(dataset) == 1
    assert len(_groups(path)) == 1
    assert len(EpisodeDataset.open(path)) == 1


def test_info_arrays_round_trip_and_older_datasets_load_without_them(tmp_path):
    path = tmp_path / "demos.zarr"
    episodes = [synthetic_episode(i, image_size=(8, 8), steps=30 + i, infos=True) for i in range(2)]
    _make(path, episodes)
    dataset = EpisodeDataset.open(path)
    assert dataset.schema["info/object_pixels"] == {"shape": [], "dtype": "int64"}
    assert {"info/object_pixels", "info/target_pixels"} <= set(dataset[0].names)
    for reader, episode in zip(dataset, episodes, strict=True):
        loaded = reader.load()
        assert_episode_equal(loaded, episode)
        assert set(loaded.observations) == set(episode.observations)  # no info among them
    np.testing.assert_array_equal(
        dataset.read(1, "info/object_pixels", 3, 9), episodes[1].infos["object_pixels"][3:9]
    )
    np.testing.assert_array_equal(
        dataset.concatenate("info/target_pixels"),
        np.concatenate([e.infos["target_pixels"] for e in episodes]),
    )

    # A dataset recorded without them: no info arrays, episodes load with empty infos, and
    # an episode that has them is stored in the dataset's format (a resumed older run).
    old = tmp_path / "old.zarr"
    _make(old, [synthetic_episode(0, image_size=(8, 8), steps=12)])
    warning = pytest.warns(UserWarning, match="begun without info/object_pixels, info/target")
    with EpisodeDataset.open(old, mode="a") as dataset, warning:
        dataset.append(synthetic_episode(1, image_size=(8, 8), steps=13, infos=True))
    dataset = EpisodeDataset.open(old)
    assert not any(name.startswith("info/") for name in dataset.schema)
    assert [reader.load().infos for reader in dataset] == [{}, {}]
    assert_episode_equal(dataset[1].load(), synthetic_episode(1, image_size=(8, 8), steps=13))


def test_one_writer_and_clear_errors(tmp_path):
    path = tmp_path / "demos.zarr"
    _make(path, [])
    writer = EpisodeDataset.open(path, mode="a")
    with pytest.raises(DatasetError, match="open for writing by another process"):
        EpisodeDataset.open(path, mode="a")
    reader = EpisodeDataset.open(path)  # readers are always welcome
    with pytest.raises(DatasetError, match="read-only"):
        reader.append(synthetic_episode(0, steps=3))
    writer.close()
    EpisodeDataset.open(path, mode="a").close()  # the lock is free again
    with pytest.raises(DatasetError, match="exists"):
        EpisodeDataset.create(path, env_id=ENV_ID)
    with pytest.raises(DatasetError, match="no dataset"):
        EpisodeDataset.open(tmp_path / "missing.zarr")
    with pytest.raises(InvalidArgumentError, match="mode"):
        EpisodeDataset.open(path, mode="w")
    zarr.open_group(tmp_path / "other.zarr", mode="w")
    with pytest.raises(DatasetError, match="not a drift episode dataset"):
        EpisodeDataset.open(tmp_path / "other.zarr")


def test_truncate_and_metadata_commit_and_appending_continues(tmp_path):
    path = tmp_path / "demos.zarr"
    episodes = [synthetic_episode(i, image_size=(8, 8), steps=10 + i) for i in range(4)]
    _make(path, episodes)
    with EpisodeDataset.open(path, mode="a") as dataset:
        dataset.truncate(2)
        dataset.update_metadata(resumed_at=2)
        assert len(_groups(path)) == 2  # the dropped episodes' arrays are gone
        with pytest.raises(InvalidArgumentError, match="num_episodes"):
            dataset.truncate(3)
        dataset.append(episodes[3])
    reopened = EpisodeDataset.open(path)
    assert reopened.metadata == {"resumed_at": 2}
    np.testing.assert_array_equal(reopened.lengths, [10, 11, 13])
    assert_episode_equal(reopened[2].load(), episodes[3])


@pytest.mark.slow
def test_sigkill_during_appends_never_loses_or_corrupts_committed_episodes(tmp_path):
    """A real writer process appends ~55 ms episodes; SIGKILL it at random moments, ten times.

    After every kill the dataset opens, holds every episode the writer reported committed
    (and at most the one it was writing), each exactly as written; a half-written episode's
    arrays are on disk but not in the index, and the next writer removes them.
    """
    path = tmp_path / "demos.zarr"
    _make(path, [])
    rng = np.random.default_rng(0)
    verified, killed_mid_write = 0, 0
    for _ in range(10):
        writer = subprocess.Popen(
            [sys.executable, "-m", "tests.data.synthetic", str(path)],
            cwd=REPO,
            stdout=subprocess.PIPE,
            text=True,
        )
        assert writer.stdout is not None
        assert writer.stdout.readline().startswith("ready")
        time.sleep(rng.uniform(0.05, 0.6))
        writer.send_signal(signal.SIGKILL)
        out = writer.stdout.read()  # through the same buffer readline used, to the end
        writer.stdout.close()
        assert writer.wait(timeout=30) == -signal.SIGKILL
        reported = [int(n) for n in re.findall(r"^committed (\d+)$", out, flags=re.MULTILINE)]
        dataset = EpisodeDataset.open(path)
        if reported:
            assert reported[-1] <= len(dataset) <= reported[-1] + 1
        committed = {dataset[i].group.split("/")[-1] for i in range(len(dataset))}
        killed_mid_write += bool(_groups(path) - committed)
        for i in range(verified, len(dataset)):
            assert_episode_equal(dataset[i].load(), synthetic_episode(i))
        verified = len(dataset)
    assert verified >= 10  # the writer got real work done between kills
    assert killed_mid_write >= 3  # and was killed in the middle of writing an episode
    with EpisodeDataset.open(path, mode="a") as dataset:
        assert _groups(path) == {dataset[i].group.split("/")[-1] for i in range(len(dataset))}
        dataset.append(synthetic_episode(len(dataset)))
    final = EpisodeDataset.open(path)
    for i in range(len(final)):
        assert_episode_equal(final[i].load(), synthetic_episode(i))
    print(f"{len(final)} episodes; {killed_mid_write}/10 kills landed mid-write")


def test_open_and_one_episode_read_touch_only_that_episode(tmp_path):
    """Opening reads the index; reading episode 7 decodes only episode 7's chunks.

    Every other episode's image chunks are overwritten with garbage: the reads that matter
    still return the exact data, a read of a garbled episode fails (so reads do decode
    chunks), and memory stays far below the size of all the images."""
    path = tmp_path / "demos.zarr"
    episodes = [synthetic_episode(i, image_size=(64, 64), steps=60) for i in range(20)]
    _make(path, episodes)
    total_image_bytes = sum(e.observations["pixels/viewpoint"].nbytes for e in episodes)
    record = json.loads((path / "zarr.json").read_text())["attributes"]["drift_dataset"]
    for i, entry in enumerate(record["episodes"]):
        if i != 7:
            chunks = path / "episodes" / entry["group"] / "observations/pixels/viewpoint/c"
            for chunk in (p for p in chunks.rglob("*") if p.is_file()):
                chunk.write_bytes(b"not a zstd frame")
    del episodes[8:], episodes[:7]  # keep only what the checks need in memory

    tracemalloc.start()
    dataset = EpisodeDataset.open(path)
    lengths = dataset.lengths
    actions = dataset.concatenate("actions")  # other arrays of every episode, no image
    _, open_peak = tracemalloc.get_traced_memory()
    tracemalloc.reset_peak()
    images = dataset.read(7, "observations/pixels/viewpoint")
    window = dataset.read(7, "observations/pixels/viewpoint", 30, 32)
    _, read_peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()

    assert len(dataset) == 20 and lengths.sum() == 1200 and actions.shape == (1200, 10)
    np.testing.assert_array_equal(images, episodes[0].observations["pixels/viewpoint"])
    np.testing.assert_array_equal(window, images[30:32])
    assert open_peak < total_image_bytes / 20  # 14.7 MB of images; open reads no image
    assert read_peak < total_image_bytes / 4  # measured: 2.4 MB, the episode is 0.74 MB
    with pytest.raises(Exception):  # noqa: B017 - zarr raises its codec's own error
        dataset.read(3, "observations/pixels/viewpoint", 0, 2)


def test_without_zarr_the_error_names_the_extra():
    """A fresh interpreter in which zarr cannot be imported: importing drift_envs.data says
    which extra to install, under the distribution's name; the environments still work."""
    code = (
        "import sys\n"
        "sys.modules['zarr'] = None  # import zarr now raises ImportError\n"
        "import drift_envs\n"
        "from drift_envs.errors import MissingDependencyError\n"
        "try:\n"
        "    import drift_envs.data\n"
        "except MissingDependencyError as exc:\n"
        "    assert isinstance(exc, ImportError)\n"
        "    print('ERROR', exc)\n"
        "import gymnasium as gym\n"
        "gym.make('DriftMVS-PickPlace-v0', obs_type='state').reset(seed=0)\n"
        "print('ENV OK')\n"
    )
    result = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=120
    )
    assert result.returncode == 0, result.stderr
    lines = dict(line.split(" ", 1) for line in result.stdout.strip().splitlines())
    assert 'pip install "drift-mvs[data]"' in lines["ERROR"]
    assert "zarr" in lines["ERROR"]
    assert lines["ENV"] == "OK"
