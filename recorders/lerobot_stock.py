"""LeRobot dataset writer through lerobot's own API (``LeRobotDataset.create`` / ``add_frame`` /
``save_episode``): the baseline of the benchmark and an option for users who want the stock path.

lerobot (and torch) are imported lazily, on first use. Per FIELD-NOTES, stock lerobot 0.4.4 is
slow (``save_episode`` runs ``embed_images`` row by row, about 17 s per minute of 250 Hz data) and
loses everything written since the last ``finalize()`` on a crash; with ``durable=True`` this
writer calls ``finalize()`` after every episode and reopens the dataset (lerobot's resume path),
which makes it durable per episode at the price of one data file per episode.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from rehabdata import schema


def stock_features() -> dict[str, dict[str, Any]]:
    """:func:`schema.lerobot_features` with tuple shapes (lerobot compares shapes as tuples)."""
    return {k: {**v, "shape": tuple(v["shape"])} for k, v in schema.lerobot_features().items()}


class StockLeRobotWriter:
    """Append episodes with ``add_frame`` + ``save_episode``; ``close()`` calls ``finalize()``."""

    def __init__(
        self,
        root: str | Path,
        *,
        fps: int,
        robot_type: str,
        repo_id: str = "rehabdata/session",
        durable: bool = False,
    ) -> None:
        from lerobot.datasets.lerobot_dataset import LeRobotDataset

        self._cls = LeRobotDataset
        self.root = Path(root)
        self.repo_id = repo_id
        self.durable = durable
        self.ds = LeRobotDataset.create(
            repo_id,
            fps=int(fps),
            features=stock_features(),
            root=self.root,
            robot_type=robot_type,
            use_videos=False,
        )
        self._keys = [(f.name, schema.lerobot_key(f), f.shape) for f in schema.FRAME_FIELDS]

    def add_episode(self, frames: np.ndarray, task: str) -> int:
        """Feed every frame through ``add_frame`` and save the episode."""
        cols = {
            name: np.ascontiguousarray(frames[name]).reshape(len(frames), *shape)
            for name, _, shape in self._keys
        }
        for i in range(len(frames)):
            fr = {key: cols[name][i] for name, key, _ in self._keys}
            fr["task"] = task
            self.ds.add_frame(fr)
        self.ds.save_episode()
        ep = self.ds.meta.total_episodes - 1
        if self.durable:
            self.ds.finalize()
            self.ds = self._cls(self.repo_id, root=self.root)
        return ep

    @property
    def total_episodes(self) -> int:
        return int(self.ds.meta.total_episodes)

    @property
    def total_frames(self) -> int:
        return int(self.ds.meta.total_frames)

    def close(self) -> dict[str, int]:
        self.ds.finalize()
        return {"episodes": self.total_episodes, "frames": self.total_frames}
