"""``--policy ws://...`` / ``--policy http://...``: the :class:`RemotePolicy` of a server."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import numpy.typing as npt

from vote_ctrl.policy.remote.client import RemotePolicy, Transport, parse_endpoint, token_from_env
from vote_ctrl.policy.remote.settings import RemoteConfig
from vote_ctrl.robot import Robot


def connect_remote(
    choice: str, remote: RemoteConfig, *, robot: Robot | None = None
) -> RemotePolicy:
    """Connect to the server ``choice`` names (openpi for ``ws://``/``wss://``, OpenVLA for
    ``http://``/``https://``) with ``[remote]``; the token comes from ``remote.token_env``.
    ``robot``: its kinematics turn tool-frame deltas into base-frame ones (``remote.frame``).
    RemoteError when it cannot connect or its metadata is unusable."""
    endpoint = parse_endpoint(choice)
    token = token_from_env(remote)
    transport: Transport
    if endpoint.protocol == "openpi":
        from vote_ctrl.policy.remote.openpi import OpenpiTransport

        transport = OpenpiTransport(endpoint, remote, token)
    else:
        from vote_ctrl.policy.remote.openvla import OpenvlaTransport

        transport = OpenvlaTransport(endpoint, remote, token)
    tool: Callable[[npt.NDArray[np.float64]], npt.NDArray[np.float64]] | None = None
    if robot is not None and remote.frame == "tool":
        kin, n = robot.new_kinematics(), robot.n_joints

        def tool(state: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
            return kin.tcp_pose(state[:n])[:3, :3]

    return RemotePolicy(transport, remote, tool_rotation=tool)
