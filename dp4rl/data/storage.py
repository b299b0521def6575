"""The on-disk demonstration dataset: one memory-mapped TorchRL storage of frames plus a committed index.

Layout of a dataset folder::

    root/
      dataset.json   how the data was made (task, camera, image size, crop box, ...), written once
      index.json     committed state: the frame storage in use, frame count, episodes, attempts
      frames-<k>/    a tensordict memmap folder of ``capacity`` frames (only the first
                     ``num_frames`` are data; the files are sparse, so the rest costs no disk)

Frames of episode ``e`` are the rows ``episodes[e].start : start + length``, each row holds one step
(the observation at ``t`` and the action taken at ``t``) and an ``episode`` column with ``e``.

Crash safety: an episode's frames are written past the committed end of the storage and flushed to disk
(fsync) before ``index.json`` is atomically replaced, so a kill at any moment leaves the last committed
index pointing at complete data, and whatever was half written is overwritten by the next run. Growing
the storage copies it into a new ``frames-<k+1>`` folder that only becomes current when the index says
so; folders the index does not name are leftovers of a killed run and are deleted.
"""

from __future__ import annotations

import json
import math
import os
import shutil
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import TensorStorage

from dp4rl.checks import check_tensor
from dp4rl.keys import EPISODE, FRAME_INDEX

__all__ = ["CONFIG_FILE", "INDEX_FILE", "DemoDataset", "DemoWriter", "FrameStorage"]

CONFIG_FILE = "dataset.json"
INDEX_FILE = "index.json"
_FORMAT = 1
_STORAGE_PREFIX = "frames-"
# Rows copied at a time when the storage grows: bounds the memory of a copy.
_COPY_CHUNK = 1024


class DemoWriter:
    """Appends episodes to a demo dataset folder, atomically, and resumes one that a kill interrupted.

    Args:
        root (path): the dataset folder (created if missing).
        config (mapping): JSON-serialisable description of how the data is made. Written to
            ``dataset.json`` by the first run; a later run must pass the same values (else
            ``ValueError`` naming the file and the differing fields), so that one dataset never mixes
            two settings.
        capacity (int, optional): frames to reserve when the storage is first created (sparse on disk);
            the storage doubles when it runs out. Defaults to 1024.

    Examples:
        >>> import tempfile, torch
        >>> from tensordict import TensorDict
        >>> root = tempfile.mkdtemp()
        >>> writer = DemoWriter(root, {"task": "toy"})
        >>> writer.commit(TensorDict(action=torch.ones(5, 2), batch_size=[5]))
        >>> writer.commit(None)  # a failed attempt: counted, nothing stored
        >>> writer.num_episodes, writer.attempts, len(DemoDataset(root).frames)
        (1, 2, 5)
    """

    def __init__(self, root: str | os.PathLike, config: Mapping[str, Any], *, capacity: int = 1024) -> None:
        self.root = Path(root)
        self.root.mkdir(parents=True, exist_ok=True)
        self.config = _canonical(config)
        self._initial_capacity = max(1, int(capacity))
        config_path = self.root / CONFIG_FILE
        if config_path.exists():
            _check_same_config(config_path, _read_json(config_path), self.config)
        else:
            _write_json_atomic(config_path, self.config)
        index_path = self.root / INDEX_FILE
        self._index = (
            _read_index(index_path)
            if index_path.exists()
            else {
                "format": _FORMAT,
                "storage": None,
                "capacity": 0,
                "num_frames": 0,
                "attempts": 0,
                "episodes": [],
            }
        )
        self._remove_uncommitted_storages()
        self._frames = None if self._index["storage"] is None else _load_frames(self.root, self._index)

    @property
    def num_episodes(self) -> int:
        """Episodes committed so far."""
        return len(self._index["episodes"])

    @property
    def attempts(self) -> int:
        """Attempts committed so far (successful or not)."""
        return int(self._index["attempts"])

    def commit(self, episode: TensorDictBase | None, **info: Any) -> None:
        """Records one attempt and, if ``episode`` is given, appends its frames (batch dim = time).

        ``episode`` must hold the same keys, trailing shapes and dtypes as the episodes before it; its
        ``episode`` column is (over)written with its index. ``info`` (JSON values, e.g. the seed) is
        kept with the episode in ``index.json``.
        """
        if episode is not None:
            if episode.batch_dims != 1 or episode.shape[0] == 0:
                raise ValueError(
                    f"DemoWriter.commit: expected a non-empty episode with batch dims [T], got {list(episode.shape)}"
                )
            length = episode.shape[0]
            episode = episode.copy()
            episode.set(EPISODE, torch.full((length,), self.num_episodes, dtype=torch.int64))
            start = int(self._index["num_frames"])
            self._reserve(start + length, episode)
            self._check_schema(episode)
            self._frames[start : start + length] = episode
            _fsync_folder(self.root / self._index["storage"])
            self._index["num_frames"] = start + length
            self._index["episodes"].append({"start": start, "length": length, **info})
        self._index["attempts"] += 1
        _write_json_atomic(self.root / INDEX_FILE, self._index)

    def _reserve(self, needed: int, example: TensorDictBase) -> None:
        capacity = int(self._index["capacity"])
        if needed <= capacity:
            return
        capacity = max(needed, 2 * capacity, self._initial_capacity)
        number = (
            0 if self._index["storage"] is None else int(self._index["storage"][len(_STORAGE_PREFIX) :]) + 1
        )
        name = f"{_STORAGE_PREFIX}{number}"
        template = self._frames[0] if self._frames is not None else example[0]
        frames = template.expand(capacity).memmap_like(self.root / name)
        count = int(self._index["num_frames"])
        for start in range(0, count, _COPY_CHUNK):
            stop = min(start + _COPY_CHUNK, count)
            frames[start:stop] = self._frames[start:stop]
        _fsync_folder(self.root / name)
        previous = self._index["storage"]
        self._index.update(storage=name, capacity=capacity)
        _write_json_atomic(self.root / INDEX_FILE, self._index)
        self._frames = frames
        if previous is not None:
            shutil.rmtree(self.root / previous)

    def _check_schema(self, episode: TensorDictBase) -> None:
        expected = set(self._frames.keys(True, True))
        received = set(episode.keys(True, True))
        if expected != received:
            raise ValueError(
                f"DemoWriter: episode keys {sorted(map(str, received))} differ from the dataset's "
                f"{sorted(map(str, expected))} in {self.root}"
            )
        for key in expected:
            stored = self._frames.get(key)
            check_tensor(str(key), episode.get(key), stored.shape[1:], dtype=stored.dtype)

    def _remove_uncommitted_storages(self) -> None:
        for path in self.root.glob(f"{_STORAGE_PREFIX}*"):
            if path.name != self._index["storage"]:
                shutil.rmtree(path)
        for path in self.root.glob("*.tmp"):
            path.unlink()


class FrameStorage(TensorStorage):
    """A :class:`~torchrl.data.TensorStorage` of frames whose gather by an index tensor is a row copy.

    ``get`` with an integer tensor of any shape ``S`` returns a tensordict of batch ``S`` (e.g. the
    ``[B, L]`` windows of :class:`~dp4rl.data.PaddedWindowSampler`), with the gathered rows'
    indices under ``frame_index`` (how :class:`~dp4rl.data.SplitWindow` tells a real next frame from
    edge padding). Each leaf is gathered with ``index_select`` over its flattened rows, which for
    image rows is ~4x faster than the advanced indexing ``TensorStorage`` uses (5 ms -> 1.2 ms for 128
    RGB-D frames at 84x84 here). Any other index (int, slice) behaves as in ``TensorStorage``.

    Args:
        storage (TensorDictBase): the frames, batch ``[N]``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> storage = FrameStorage(TensorDict(rgb=torch.arange(10).view(5, 2), batch_size=[5]))
        >>> rows = storage.get(torch.tensor([[0, 1], [4, 4]]))
        >>> rows["rgb"].shape, rows["frame_index"].tolist()
        (torch.Size([2, 2, 2]), [[0, 1], [4, 4]])
    """

    def get(self, index):
        if not is_row_index(index):
            return super().get(index)
        frames = self._frames(index)
        out = frames.apply(lambda value: gather_rows(value, index), batch_size=index.shape)
        out.set(FRAME_INDEX, index.long())
        return out

    def _frames(self, index: torch.Tensor) -> TensorDictBase:
        """The stored frames, after checking that ``index`` is in range."""
        rows = index.reshape(-1)
        if rows.numel() and (int(rows.min()) < 0 or int(rows.max()) >= len(self)):
            raise IndexError(f"{type(self).__name__}: index out of range [0, {len(self)})")
        return self._storage[: len(self)]


def is_row_index(index) -> bool:
    """Whether ``index`` is an integer tensor, which FrameStorage gathers row by row."""
    return isinstance(index, torch.Tensor) and index.dtype in (torch.int64, torch.int32)


def gather_rows(value: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """``value[index]`` for an integer ``index`` of any shape, as one ``index_select`` over flattened rows."""
    flat = value.reshape(value.shape[0], -1).index_select(0, index.reshape(-1))
    return flat.reshape(*index.shape, *value.shape[1:])


class DemoDataset:
    """A demo dataset folder written by :class:`DemoWriter`, opened read-only as memory-mapped frames.

    Args:
        root (path): the dataset folder.

    Attributes:
        frames (TensorDict): all frames, batch ``[num_frames]``, memory-mapped (nothing is read until
            indexed). ``frames["action"]`` is the whole action column, e.g. to fit a normalizer.
        config (dict): the contents of ``dataset.json``.
        episodes (list of dict): per episode ``start``, ``length`` and what the writer recorded.

    Raises:
        FileNotFoundError: if ``root``, its index or its frame storage is missing.
        ValueError: if the index is corrupt or a storage file is shorter than the index says.

    Examples:
        >>> import tempfile, torch
        >>> from tensordict import TensorDict
        >>> root = tempfile.mkdtemp()
        >>> writer = DemoWriter(root, {"task": "toy"})
        >>> for length in (3, 4):
        ...     writer.commit(TensorDict(action=torch.rand(length, 2), batch_size=[length]))
        >>> data = DemoDataset(root)
        >>> len(data), data.num_frames, data.episode(1)["episode"].tolist()
        (2, 7, [1, 1, 1, 1])
    """

    def __init__(self, root: str | os.PathLike) -> None:
        self.root = Path(root)
        if not self.root.is_dir():
            raise FileNotFoundError(f"no demo dataset at {self.root}: the folder does not exist")
        index_path = self.root / INDEX_FILE
        if not index_path.exists():
            raise FileNotFoundError(
                f"{index_path} is missing: {self.root} is not a dp4rl demo dataset, or its collection was "
                "stopped before the first episode was committed"
            )
        self._index = _read_index(index_path)
        config_path = self.root / CONFIG_FILE
        self.config = _read_json(config_path) if config_path.exists() else {}
        self.episodes: list[dict[str, Any]] = list(self._index["episodes"])
        if not self.episodes:
            raise ValueError(f"{index_path} lists no episode: the dataset is empty")
        self.frames = _load_frames(self.root, self._index)[: self._index["num_frames"]]

    def __len__(self) -> int:
        return len(self.episodes)

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(root={str(self.root)!r}, episodes={len(self)}, frames={self.num_frames})"
        )

    @property
    def num_frames(self) -> int:
        return int(self._index["num_frames"])

    @property
    def attempts(self) -> int:
        return int(self._index["attempts"])

    def episode(self, number: int) -> TensorDictBase:
        """The frames of episode ``number``, batch ``[T]`` (memory-mapped views)."""
        episode = self.episodes[number]
        return self.frames[episode["start"] : episode["start"] + episode["length"]]

    def storage(self) -> FrameStorage:
        """The frames as a TorchRL storage, for a :class:`~torchrl.data.ReplayBuffer`."""
        return FrameStorage(self.frames)


def _load_frames(root: Path, index: Mapping[str, Any]) -> TensorDictBase:
    folder = root / index["storage"]
    meta_path = folder / "meta.json"
    if not meta_path.exists():
        raise FileNotFoundError(
            f"{folder} (the frame storage named by {root / INDEX_FILE}) is missing or incomplete"
        )
    meta = _read_json(meta_path)
    # Opening a memmap silently extends a short file with zeros, so a truncated file is caught here.
    for name, entry in meta.items():
        if not isinstance(entry, dict) or "shape" not in entry:
            continue
        path = folder / f"{name}.memmap"
        itemsize = getattr(torch, entry["dtype"].removeprefix("torch.")).itemsize
        expected = math.prod(entry["shape"]) * itemsize
        size = path.stat().st_size if path.exists() else None
        if size != expected:
            raise ValueError(
                f"{path} is truncated or missing: {size} bytes, expected {expected} for {name!r} of shape {entry['shape']}"
            )
    frames = TensorDict.load_memmap(folder)
    if frames.shape[0] < index["num_frames"]:
        raise ValueError(
            f"{folder} holds {frames.shape[0]} frames, but {root / INDEX_FILE} says {index['num_frames']}"
        )
    return frames


def _read_index(path: Path) -> dict[str, Any]:
    index = _read_json(path)
    missing = {"format", "storage", "capacity", "num_frames", "attempts", "episodes"} - set(index)
    if missing:
        raise ValueError(f"{path} is not a dp4rl demo index: missing {sorted(missing)}")
    if index["format"] != _FORMAT:
        raise ValueError(f"{path} has format {index['format']}, this dp4rl reads format {_FORMAT}")
    return index


def _read_json(path: Path) -> dict[str, Any]:
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as error:
        raise ValueError(f"{path} is corrupt (not valid JSON: {error})") from error


def _write_json_atomic(path: Path, value: Mapping[str, Any]) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w") as file:
        json.dump(value, file, indent=1)
        file.flush()
        os.fsync(file.fileno())
    os.replace(tmp, path)
    _fsync_path(path.parent)


def _fsync_path(path: Path) -> None:
    descriptor = os.open(path, os.O_RDONLY)
    try:
        os.fsync(descriptor)
    finally:
        os.close(descriptor)


def _fsync_folder(folder: Path) -> None:
    # On Linux, fsync also writes back the pages dirtied through the files' shared memory maps.
    for path in folder.iterdir():
        _fsync_path(path)
    _fsync_path(folder)


def _canonical(config: Mapping[str, Any]) -> dict[str, Any]:
    # A JSON round trip turns tuples into lists, so a config compares equal to what was written.
    return json.loads(json.dumps(dict(config)))


def _check_same_config(path: Path, stored: Mapping[str, Any], requested: Mapping[str, Any]) -> None:
    differing = {key for key in stored.keys() | requested.keys() if stored.get(key) != requested.get(key)}
    if differing:
        details = ", ".join(
            f"{key}: {stored.get(key)!r} on disk vs {requested.get(key)!r} now" for key in sorted(differing)
        )
        raise ValueError(
            f"{path} was written with other settings ({details}); use another root or the same settings"
        )
