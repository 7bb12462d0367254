"""The frames the app browses: a nuScenes folder read through `NuScenesFrames`, with an LRU frame cache.

Loading a 10-sweep frame takes tens of milliseconds; stepping back and forth and several tabs on one
frame should not pay that again, so the last few frames stay in memory (a `lite` frame is ~1-3 MB).
Models of different input configs (the user's checkpoint vs the zoo's) need the same sample assembled
with different sweep counts, so there is one loader and cache per distinct pair of sweep counts; the
displayed points are those of the source's default config.
"""

from __future__ import annotations

import logging
import threading
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

from lirafusion.config import InputConfig
from lirafusion.data.frame import Frame
from lirafusion.data.nuscenes_frames import NuScenesFrames
from lirafusion.errors import DatasetError

log = logging.getLogger(__name__)

# Frames kept in memory: a few seconds of playback either way plus the other tabs' frames.
FRAME_CACHE_SIZE = 24


class SceneLike(Protocol):
    name: str
    description: str
    is_rain: bool
    sample_tokens: tuple[str, ...]


class FramesLike(Protocol):
    """What `NuScenesFrames` offers and the app uses (tests may pass any object with these)."""

    @property
    def scenes(self) -> list[SceneLike]: ...

    def frame(self, sample_token: str) -> Frame: ...


@dataclass(frozen=True)
class SceneEntry:
    name: str
    description: str
    is_rain: bool
    sample_tokens: tuple[str, ...]

    @property
    def label(self) -> str:
        """The scene dropdown's text: name, weather and frame count."""
        weather = "rain" if self.is_rain else "dry"
        return f"{self.name} · {weather} · {len(self.sample_tokens)} frames"


class _CachedFrames:
    """One loader with its LRU frame cache."""

    def __init__(self, frames: FramesLike, cache_size: int):
        self.frames = frames
        self._cache: OrderedDict[str, Frame] = OrderedDict()
        self._cache_size = max(1, cache_size)
        self._lock = threading.Lock()  # the devkit's tables are shared; one reader at a time
        self.loads = 0

    def frame(self, sample_token: str) -> Frame:
        with self._lock:
            f = self._cache.get(sample_token)
            if f is not None:
                self._cache.move_to_end(sample_token)
                return f
            f = self.frames.frame(sample_token)
            self.loads += 1
            self._cache[sample_token] = f
            while len(self._cache) > self._cache_size:
                self._cache.popitem(last=False)
            return f

    def cached(self, sample_token: str) -> bool:
        with self._lock:
            return sample_token in self._cache


SweepCounts = tuple[int, int]  # (LiDAR, radar), keyframe included: all of an InputConfig a loader depends on


def sweep_counts(inputs: InputConfig) -> SweepCounts:
    return inputs.lidar_sweeps, inputs.radar_sweeps


class FrameSource:
    """Scenes and frames of one dataset, thread-safe, with an LRU frame cache per input config.

    `frames` delivers the default config `inputs`; `loader(inputs)` opens a loader of another config.
    Without a loader (tests' fixed frames) every config is served the default frames.
    """

    def __init__(self, frames: FramesLike, cache_size: int = FRAME_CACHE_SIZE, name: str = "",
                 inputs: InputConfig | None = None, loader: Callable[[InputConfig], FramesLike] | None = None):
        self.name = name
        self.scenes: list[SceneEntry] = [
            SceneEntry(s.name, s.description, bool(s.is_rain), tuple(s.sample_tokens)) for s in frames.scenes
        ]
        self.scenes = [s for s in self.scenes if s.sample_tokens]
        if not self.scenes:
            raise DatasetError(f"{name or 'dataset'}: no scene with keyframes to browse")
        self._cache_size = cache_size
        self._default = _CachedFrames(frames, cache_size)
        self._default_counts = sweep_counts(inputs) if inputs is not None else None
        self._loader = loader
        self._by_counts: dict[SweepCounts, _CachedFrames] = {}
        self._lock = threading.Lock()

    @property
    def loads(self) -> int:
        """Frames read from disk, over every input config."""
        with self._lock:
            others = list(self._by_counts.values())
        return self._default.loads + sum(c.loads for c in others)

    @property
    def input_configs(self) -> list[SweepCounts]:
        """The sweep counts with a loader of their own (beyond the default)."""
        with self._lock:
            return list(self._by_counts)

    def token(self, scene_index: int, frame_index: int) -> str:
        if not 0 <= scene_index < len(self.scenes):
            raise IndexError(f"scene index {scene_index} out of range 0..{len(self.scenes) - 1}")
        tokens = self.scenes[scene_index].sample_tokens
        if not 0 <= frame_index < len(tokens):
            raise IndexError(f"frame index {frame_index} out of range 0..{len(tokens) - 1} in {self.scenes[scene_index].name}")
        return tokens[frame_index]

    def scene_index(self, name: str) -> int:
        for i, s in enumerate(self.scenes):
            if s.name == name:
                return i
        raise DatasetError(f"{self.name or 'dataset'}: no scene named {name!r}; scenes are {[s.name for s in self.scenes]}")

    def _frames_for(self, inputs: InputConfig | None) -> _CachedFrames:
        if inputs is None or self._loader is None or sweep_counts(inputs) == self._default_counts:
            return self._default
        counts = sweep_counts(inputs)
        with self._lock:
            c = self._by_counts.get(counts)
            if c is None:
                # Opened under the lock: two tabs asking at once must not index the tables twice.
                c = self._by_counts[counts] = _CachedFrames(self._loader(inputs), self._cache_size)
                log.info("%s: frames with %d LiDAR / %d radar sweeps", self.name or "dataset", *counts)
            return c

    def frame(self, sample_token: str, inputs: InputConfig | None = None) -> Frame:
        """The sample assembled for `inputs` (default: the source's own config, which the viewers draw)."""
        return self._frames_for(inputs).frame(sample_token)

    def cached(self, sample_token: str, inputs: InputConfig | None = None) -> bool:
        return self._frames_for(inputs).cached(sample_token)


def open_dataset(dataroot: str | Path, version: str, inputs: InputConfig) -> FrameSource:
    """A nuScenes dataset folder read with `inputs`' sweep counts, and any other config's on request."""

    def loader(cfg: InputConfig) -> NuScenesFrames:
        return NuScenesFrames.for_inputs(dataroot, version, cfg)

    frames = loader(inputs)
    log.info("dataset %s/%s: %d scenes", dataroot, version, len(frames.scenes))
    return FrameSource(frames, name=f"{dataroot}/{version}", inputs=inputs, loader=loader)
