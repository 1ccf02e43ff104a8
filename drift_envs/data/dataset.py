"""An on-disk dataset of episodes in zarr, with atomic appends and lazy reads.

Layout of ``demos.zarr`` (a zarr v3 directory store)::

    zarr.json                      the root group; its attribute "drift_dataset" is the index
    episodes/<group>/actions             (T, action_dim) float32
    episodes/<group>/rewards             (T,) float64
    episodes/<group>/is_expert_label     (T,) bool
    episodes/<group>/observations/agent_pos, .../environment_state, .../pixels/viewpoint
    episodes/<group>/info/object_pixels, .../target_pixels   (T,) int64, when recorded
    .drift.lock                    held (flock) by the one writer

The index (``zarr.json``'s attributes) holds the format version, the env id and keywords the
data was made with, free-form metadata, the per-step schema and one entry per *committed*
episode: its group, length, success, number of expert labels and attributes.

``info/<key>`` holds a numeric value of the env's info per step, the one that describes
observation ``t`` (:attr:`Episode.infos`): the recorders keep the visibility counts
(``object_pixels``, ``target_pixels``: what the arm camera's image ``t`` shows) where the env
reports them. Datasets recorded without them have no ``info/`` arrays. The first episode sets
the schema: a later episode must have every ``info/`` array the dataset has, and the ones it
has beyond those are not stored, with a warning (so a run begun before they were recorded
resumes into a dataset of one format).

**Atomic append.** An episode's arrays are written first, into a new group that the index
does not name; then a new ``zarr.json`` is written to a temporary file, flushed to disk and
renamed over the old one (``os.replace``, atomic on POSIX). That rename is the commit: a
process killed at any moment leaves either the old index or the new one, never a partial
one, and readers only look at the groups the index names. A group left behind by a killed
writer is deleted by the next writer before it writes. ``truncate`` commits the same way
(a shorter index), so a resumed run can drop episodes appended after its last checkpoint.
This protects against the death of the writing process (and of its readers); it does not
fsync every chunk, so it does not promise to survive a power cut of the machine.

**Lazy reads.** Opening reads ``zarr.json`` only. Every array is read on demand, by slice:
images are chunked 16 steps at a time, so reading two frames of a window touches one or two
chunks of one episode; the other arrays are one chunk per episode.

One writer at a time (``mode="a"`` takes an exclusive lock); any number of readers, each of
which sees the index as it was when it opened (``refresh()`` reads it again).
"""

from __future__ import annotations

import fcntl
import json
import os
import secrets
import shutil
import warnings
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from drift_envs.data.episode import INFO_PREFIX, Episode
from drift_envs.errors import DatasetError, InvalidArgumentError, MissingDependencyError

try:
    import zarr
    from zarr.storage import LocalStore
except ImportError as exc:  # the optional extra is not installed (the cause is chained)
    raise MissingDependencyError(
        "drift_envs.data (demonstration datasets) needs zarr 3, which is not installed; "
        'install the extra "data" with: pip install "drift-mvs[data]"'
    ) from exc

FORMAT = "drift-episodes"
FORMAT_VERSION = 1
INDEX_KEY = "drift_dataset"
IMAGE_CHUNK_STEPS = 16  # steps per chunk of an image array
LOCK_FILE = ".drift.lock"
EPISODES = "episodes"
MODES = ("r", "a")


def _write_json_atomically(path: Path, document: dict[str, Any]) -> None:
    """Write ``document`` to ``path`` so that readers see the old file or the new, whole."""
    tmp = path.with_name(f".{path.name}.{secrets.token_hex(4)}.tmp")
    with open(tmp, "w") as f:
        json.dump(document, f)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def _chunks(name: str, shape: tuple[int, ...], dtype: np.dtype) -> tuple[int, ...]:
    if dtype == np.uint8 and len(shape) >= 3:  # images: a few steps per chunk
        return (min(shape[0], IMAGE_CHUNK_STEPS), *shape[1:])
    return shape  # one chunk per episode


class EpisodeReader:
    """One committed episode, read lazily: arrays are fetched by slice on demand."""

    def __init__(self, dataset: EpisodeDataset, index: int, entry: dict[str, Any]):
        self.dataset = dataset
        self.index = index
        self.group = f"{EPISODES}/{entry['group']}"
        self.length: int = entry["length"]
        self.success: bool = entry["success"]
        self.expert_labels: int = entry["expert_labels"]
        self.attrs: dict[str, Any] = entry["attrs"]
        self._arrays: dict[str, zarr.Array] = {}

    def __len__(self) -> int:
        return self.length

    def __repr__(self) -> str:
        return f"EpisodeReader(index={self.index}, length={self.length}, success={self.success})"

    @property
    def names(self) -> list[str]:
        """The stored arrays: ``actions``, ``rewards``, ``is_expert_label``,
        ``observations/<key>`` and ``info/<key>`` (where recorded)."""
        return list(self.dataset.schema)

    def array(self, name: str) -> zarr.Array:
        """The zarr array ``name`` of this episode (nothing is read until it is sliced)."""
        if name not in self.dataset.schema:
            raise InvalidArgumentError(f"no array {name!r} in the dataset; it has {self.names}")
        if name not in self._arrays:
            self._arrays[name] = zarr.open_array(self.dataset.store, path=f"{self.group}/{name}")
        return self._arrays[name]

    def read(self, name: str, start: int = 0, stop: int | None = None) -> np.ndarray:
        """Steps ``start:stop`` of the array ``name`` (only the chunks they lie in are read)."""
        return self.array(name)[start:stop]

    def observation(self, key: str, start: int = 0, stop: int | None = None) -> np.ndarray:
        """Steps ``start:stop`` of the observation ``key`` (e.g. ``"pixels/viewpoint"``)."""
        return self.read(f"observations/{key}", start, stop)

    def load(self) -> Episode:
        """The whole episode in memory (``infos`` empty for a dataset recorded without)."""
        obs_names = [n for n in self.names if n.startswith("observations/")]
        info_names = [n for n in self.names if n.startswith(INFO_PREFIX)]
        return Episode(
            observations={n.removeprefix("observations/"): self.read(n) for n in obs_names},
            actions=self.read("actions"),
            rewards=self.read("rewards"),
            is_expert_label=self.read("is_expert_label"),
            success=self.success,
            attrs=dict(self.attrs),
            infos={n.removeprefix(INFO_PREFIX): self.read(n) for n in info_names},
        )


class EpisodeDataset:
    """Episodes of one environment on disk (zarr); see the module docstring for the format.

    Make one with :meth:`create`, open one with :meth:`open` (``mode="r"`` to read,
    ``"a"`` to append). Indexing gives lazy :class:`EpisodeReader` objects::

        with EpisodeDataset.create("demos.zarr", env_id="DriftMVS-PickPlace-v0") as ds:
            ds.append(episode)
        ds = EpisodeDataset.open("demos.zarr")
        ds.lengths, ds.successes                       # from the index, no array is read
        window = ds.read(3, "observations/pixels/viewpoint", 10, 12)   # two frames
    """

    def __init__(self, path: Path, writable: bool):
        """Use :meth:`create` or :meth:`open`."""
        self.path = path
        self.writable = writable
        self._warned_dropped = False  # warn once per handle about info arrays not stored
        self._lock: int | None = None
        if writable:
            self._lock = os.open(path / LOCK_FILE, os.O_RDWR | os.O_CREAT, 0o644)
            try:
                fcntl.flock(self._lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                os.close(self._lock)
                self._lock = None
                raise DatasetError(f"{path} is open for writing by another process") from None
        self.store = LocalStore(path, read_only=not writable)
        self._root_meta: dict[str, Any] = {}
        self._record: dict[str, Any] = {}
        self._readers: dict[int, EpisodeReader] = {}
        self.refresh()
        if writable:
            self._remove_uncommitted()

    # --------------------------------------------------------------------- creation

    @classmethod
    def create(
        cls,
        path: str | os.PathLike[str],
        *,
        env_id: str,
        env_kwargs: dict[str, Any] | None = None,
        metadata: dict[str, Any] | None = None,
        overwrite: bool = False,
    ) -> EpisodeDataset:
        """A new, empty dataset at ``path``, open for appending.

        ``env_id`` and ``env_kwargs`` record what the episodes are made with (``gym.make``'s
        arguments); ``metadata`` is free-form JSON (how the data was collected, ...). The
        dataset appears at ``path`` whole or not at all (made aside, then renamed).
        """
        path = Path(path)
        record = {
            "format": FORMAT,
            "format_version": FORMAT_VERSION,
            "env_id": str(env_id),
            "env_kwargs": dict(env_kwargs or {}),
            "metadata": dict(metadata or {}),
            "schema": {},
            "episodes": [],
        }
        try:
            json.dumps(record)
        except TypeError as exc:
            raise InvalidArgumentError(f"env_kwargs and metadata must be JSON: {exc}") from exc
        if path.exists():
            if not overwrite:
                raise DatasetError(f"{path} exists; pass overwrite=True to replace it")
            shutil.rmtree(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        staging = path.with_name(f".{path.name}.{secrets.token_hex(4)}.creating")
        zarr.open_group(LocalStore(staging), mode="w")
        meta = json.loads((staging / "zarr.json").read_text())
        meta["attributes"] = {INDEX_KEY: record}
        _write_json_atomically(staging / "zarr.json", meta)
        os.rename(staging, path)
        return cls(path, writable=True)

    @classmethod
    def open(cls, path: str | os.PathLike[str], mode: str = "r") -> EpisodeDataset:
        """An existing dataset: ``mode="r"`` to read, ``"a"`` to append (one writer)."""
        if mode not in MODES:
            raise InvalidArgumentError(f"mode must be one of {MODES}, got {mode!r}")
        path = Path(path)
        if not (path / "zarr.json").is_file():
            raise DatasetError(f"no dataset at {path}")
        return cls(path, writable=mode == "a")

    def refresh(self) -> None:
        """Read the index again (a reader sees episodes committed since it opened)."""
        meta = json.loads((self.path / "zarr.json").read_text())
        record = meta.get("attributes", {}).get(INDEX_KEY)
        if not record or record.get("format") != FORMAT:
            raise DatasetError(f"{self.path} is a zarr group but not a drift episode dataset")
        if record["format_version"] > FORMAT_VERSION:
            raise DatasetError(
                f"{self.path} has format version {record['format_version']}; this drift "
                f"reads up to {FORMAT_VERSION}"
            )
        self._root_meta, self._record = meta, record
        self._readers = {}

    def close(self) -> None:
        """Release the writer's lock (a reader holds nothing)."""
        if self._lock is not None:
            fcntl.flock(self._lock, fcntl.LOCK_UN)
            os.close(self._lock)
            self._lock = None
        self.writable = False

    def __enter__(self) -> EpisodeDataset:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __del__(self) -> None:
        if getattr(self, "_lock", None) is not None:
            self.close()

    # ---------------------------------------------------------------------- reading

    @property
    def env_id(self) -> str:
        return self._record["env_id"]

    @property
    def env_kwargs(self) -> dict[str, Any]:
        return dict(self._record["env_kwargs"])

    @property
    def metadata(self) -> dict[str, Any]:
        return dict(self._record["metadata"])

    @property
    def schema(self) -> dict[str, dict[str, Any]]:
        """Per array name: the shape of one step and the dtype (set by the first episode)."""
        return dict(self._record["schema"])

    def __len__(self) -> int:
        return len(self._record["episodes"])

    def __repr__(self) -> str:
        return f"EpisodeDataset({str(self.path)!r}, {len(self)} episodes, {self.env_id})"

    @property
    def lengths(self) -> np.ndarray:
        """Steps per episode, (num_episodes,) int64."""
        return np.array([e["length"] for e in self._record["episodes"]], dtype=np.int64)

    @property
    def episode_ends(self) -> np.ndarray:
        """Cumulative lengths: episode ``i`` is steps ``ends[i-1]:ends[i]`` of the whole."""
        return np.cumsum(self.lengths)

    @property
    def successes(self) -> np.ndarray:
        return np.array([e["success"] for e in self._record["episodes"]], dtype=bool)

    @property
    def expert_label_counts(self) -> np.ndarray:
        return np.array([e["expert_labels"] for e in self._record["episodes"]], dtype=np.int64)

    def __getitem__(self, index: int) -> EpisodeReader:
        n = len(self)
        if not isinstance(index, (int, np.integer)) or not -n <= index < n:
            raise IndexError(f"episode index {index!r} out of range for {n} episodes")
        index = int(index) % n
        if index not in self._readers:
            self._readers[index] = EpisodeReader(self, index, self._record["episodes"][index])
        return self._readers[index]

    def __iter__(self) -> Iterator[EpisodeReader]:
        for i in range(len(self)):
            yield self[i]

    def read(self, episode: int, name: str, start: int = 0, stop: int | None = None) -> np.ndarray:
        """Steps ``start:stop`` of array ``name`` of ``episode`` (lazily, by chunk)."""
        return self[episode].read(name, start, stop)

    def concatenate(self, name: str) -> np.ndarray:
        """Array ``name`` of every episode, end to end (split it with :attr:`episode_ends`).

        Meant for the small arrays (actions, agent_pos, environment_state); images are better
        read by window.
        """
        if not len(self):
            spec = self.schema.get(name)
            if spec is None:
                raise InvalidArgumentError(f"no array {name!r} in the dataset")
            return np.zeros((0, *spec["shape"]), dtype=spec["dtype"])
        return np.concatenate([episode.read(name) for episode in self])

    # ---------------------------------------------------------------------- writing

    def append(self, episode: Episode) -> int:
        """Write ``episode`` and commit it atomically; return its index.

        ``episode`` is an :class:`Episode` or any object with the same fields
        (``observations``, ``actions``, ``rewards``, ``is_expert_label``, ``success``,
        ``attrs``; ``infos`` optional), such as drift_policy's ``RolloutEpisode``. Its
        ``info/`` arrays that the dataset's first episode did not have are not stored (see the
        module docstring).
        """
        self._require_writable()
        if not isinstance(episode, Episode):
            try:
                episode = Episode(
                    observations=dict(episode.observations),
                    actions=episode.actions,
                    rewards=episode.rewards,
                    is_expert_label=episode.is_expert_label,
                    success=episode.success,
                    attrs=dict(episode.attrs),
                    infos=dict(getattr(episode, "infos", {})),
                )
            except AttributeError as exc:
                raise InvalidArgumentError(
                    f"append needs an Episode or an object with its fields: {exc}"
                ) from exc
        episode = episode.validated()
        arrays = episode.arrays()
        if self._record["schema"]:  # info arrays the dataset does not have are not stored
            have = self._record["schema"]
            dropped = sorted(n for n in arrays if n.startswith(INFO_PREFIX) and n not in have)
            if dropped and not self._warned_dropped:
                warnings.warn(
                    f"{self.path}: the dataset was begun without {', '.join(dropped)}; "
                    "these per-step values are not stored in it",
                    stacklevel=2,
                )
                self._warned_dropped = True
            arrays = {n: a for n, a in arrays.items() if n not in dropped}
        schema = {
            name: {"shape": list(arr.shape[1:]), "dtype": str(arr.dtype)}
            for name, arr in arrays.items()
        }
        if self._record["schema"] and schema != self._record["schema"]:
            raise InvalidArgumentError(_schema_mismatch(self._record["schema"], schema))
        self._remove_uncommitted()
        index = len(self)
        group = f"{index:06d}_{secrets.token_hex(4)}"
        for name, arr in arrays.items():
            zarr.create_array(
                self.store,
                name=f"{EPISODES}/{group}/{name}",
                data=arr,
                chunks=_chunks(name, arr.shape, arr.dtype),
            )
        entry = {
            "group": group,
            "length": len(episode),
            "success": episode.success,
            "expert_labels": int(episode.is_expert_label.sum()),
            "attrs": episode.attrs,
        }
        record = dict(self._record, schema=schema, episodes=[*self._record["episodes"], entry])
        self._commit(record)  # the episode exists from here on
        return index

    def truncate(self, num_episodes: int) -> None:
        """Keep the first ``num_episodes`` episodes and drop the rest, atomically."""
        self._require_writable()
        if not isinstance(num_episodes, (int, np.integer)) or not 0 <= num_episodes <= len(self):
            raise InvalidArgumentError(
                f"num_episodes must be an int in [0, {len(self)}], got {num_episodes!r}"
            )
        episodes = self._record["episodes"][: int(num_episodes)]
        self._commit(dict(self._record, episodes=episodes))
        self._remove_uncommitted()

    def update_metadata(self, **items: Any) -> None:
        """Merge ``items`` into the metadata, atomically."""
        self._require_writable()
        metadata = {**self._record["metadata"], **items}
        try:
            json.dumps(metadata)
        except TypeError as exc:
            raise InvalidArgumentError(f"metadata must be JSON-serialisable: {exc}") from exc
        self._commit(dict(self._record, metadata=metadata))

    def _require_writable(self) -> None:
        if not self.writable:
            raise DatasetError(f"{self.path} is open read-only; open it with mode='a'")

    def _commit(self, record: dict[str, Any]) -> None:
        meta = dict(self._root_meta, attributes={INDEX_KEY: record})
        _write_json_atomically(self.path / "zarr.json", meta)
        self._root_meta, self._record = meta, record
        self._readers = {}

    def _remove_uncommitted(self) -> None:
        """Delete episode groups the index does not name (left by a killed writer)."""
        folder = self.path / EPISODES
        if not folder.is_dir():
            return
        committed = {e["group"] for e in self._record["episodes"]}
        for child in folder.iterdir():
            if child.is_dir() and child.name not in committed:
                shutil.rmtree(child)


def _schema_mismatch(have: dict[str, Any], got: dict[str, Any]) -> str:
    for name in sorted(set(have) | set(got)):
        if have.get(name) != got.get(name):
            return (
                f"episode does not match the dataset's schema: {name!r} is {got.get(name)} in "
                f"the episode but {have.get(name)} in the dataset"
            )
    return "episode does not match the dataset's schema"  # pragma: no cover
