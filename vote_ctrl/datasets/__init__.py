"""Dataset formats of other stacks (read and written without their libraries).

- :mod:`vote_ctrl.datasets.lerobot`: LeRobotDataset v3.0 (``meta/info.json``, parquet data and
  episode tables, images embedded as PNG).
"""
