"""Training windows over a dataset (DESIGN §6), as views: index ranges, never copies.

Policy: 128-step windows every 32 steps (885 over 15 × 2,000), a 64-step sub-window sampled from
each. World model: 600-step windows every 100 steps (225), a 500-step sub-window sampled from each.
Windows never cross an episode boundary.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from aifnav.data.dataset import Dataset


@dataclass(frozen=True)
class Windowing:
    window: int
    stride: int
    sample: int

    def __post_init__(self) -> None:
        if not 0 < self.sample <= self.window:
            raise ValueError(f"sample must be in (0, window={self.window}], got {self.sample}")
        if self.stride <= 0:
            raise ValueError(f"stride must be positive, got {self.stride}")


POLICY_WINDOWS = Windowing(window=128, stride=32, sample=64)
WORLD_MODEL_WINDOWS = Windowing(window=600, stride=100, sample=500)


class WindowView:
    """The windows of one windowing over chosen episodes of a dataset."""

    def __init__(self, dataset: Dataset, windowing: Windowing,
                 episodes: list[int] | None = None) -> None:
        self.dataset = dataset
        self.windowing = windowing
        eps = range(len(dataset.episodes)) if episodes is None else episodes
        starts = []
        for e in eps:
            s, t = (int(v) for v in dataset.episodes[e])
            starts.extend(range(s, t - windowing.window + 1, windowing.stride))
        self.starts = np.asarray(starts, np.int64)

    def __len__(self) -> int:
        return len(self.starts)

    def window(self, i: int) -> tuple[int, int]:
        """[start, end) of window i."""
        s = int(self.starts[i])
        return s, s + self.windowing.window

    def sample(self, i: int, rng: np.random.Generator) -> tuple[int, int]:
        """[start, end) of a random ``sample``-step sub-window of window i."""
        s, _ = self.window(i)
        off = int(rng.integers(0, self.windowing.window - self.windowing.sample + 1))
        return s + off, s + off + self.windowing.sample


def split_episodes(dataset: Dataset, held_out: int = 1) -> tuple[list[int], list[int]]:
    """(train, held-out) episode indices: the last ``held_out`` episodes are held out."""
    e = len(dataset.episodes)
    if e <= held_out:
        return list(range(e)), list(range(e))
    return list(range(e - held_out)), list(range(e - held_out, e))
