"""The referee of ``vote-ctrl export --format lerobot``: loads DIR with the standalone
``lerobot-dataset`` package (module ``ledataset``), offline from the local folder, and prints
what it read as one JSON object on stdout.

Run with the referee environment's python (scripts/lerobot_referee_env.sh builds it), never
ours: ``.venv-lerobot/bin/python tests/lerobot_referee.py DIR``. Printed: fps, features
(dtype, shape, names), the episode and frame counts, each episode's frame range
``[dataset_from_index, dataset_to_index)`` and length, the tasks, and every frame's values
(images as uint8 ``[H, W, 3]``, back from LeRobot's float ``[3, H, W]`` on [0, 1]).
"""

from __future__ import annotations

import json
import os
import sys
from typing import Any

os.environ.setdefault("HF_HUB_OFFLINE", "1")


def main(root: str) -> dict[str, Any]:
    import torch
    from ledataset.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset("vote-ctrl/export", root=root)
    meta = ds.meta
    episodes = [
        {
            "episode_index": int(e["episode_index"]),
            "from": int(e["dataset_from_index"]),
            "to": int(e["dataset_to_index"]),
            "length": int(e["length"]),
            "tasks": list(e["tasks"]),
        }
        for e in meta.episodes
    ]
    frames = []
    for i in range(len(ds)):
        item = ds[i]
        frame: dict[str, Any] = {}
        for key, value in item.items():
            if key in meta.camera_keys:
                frame[key] = (value.permute(1, 2, 0) * 255).round().to(torch.uint8).tolist()
            elif isinstance(value, torch.Tensor):
                frame[key] = value.tolist()
            else:
                frame[key] = value
        frames.append(frame)
    return {
        "fps": meta.fps,
        "features": {
            k: {"dtype": v["dtype"], "shape": list(v["shape"]), "names": v.get("names")}
            for k, v in meta.features.items()
        },
        "camera_keys": list(meta.camera_keys),
        "num_episodes": ds.num_episodes,
        "num_frames": ds.num_frames,
        "episodes": episodes,
        "tasks": [str(t) for t in meta.tasks.index],
        "stats_keys": sorted(meta.stats) if meta.stats is not None else None,
        "frames": frames,
    }


if __name__ == "__main__":
    print(json.dumps(main(sys.argv[1])))
