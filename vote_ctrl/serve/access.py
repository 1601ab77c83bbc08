"""Who may reach a served policy: the bind address and the bearer token.

``vote-ctrl serve`` binds the loopback interface unless told otherwise (openpi's and OpenVLA's
servers bind 0.0.0.0: anyone on the network could drive the robot's policy). A token, when
set, must come with every connection or request as ``Authorization: Bearer TOKEN`` (openpi's
client sends ``Api-Key TOKEN``: accepted too); a request without it is refused before it is
read, and never reaches the policy.
"""

from __future__ import annotations

import hmac
import ipaddress
import socket


def is_loopback(host: str) -> bool:
    """Whether ``host`` (a name or an address) is this machine's loopback interface only."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        try:
            return all(
                ipaddress.ip_address(info[4][0]).is_loopback
                for info in socket.getaddrinfo(host, None)
            )
        except (OSError, ValueError):
            return False


def token_ok(header: str | None, token: str) -> bool:
    """Whether an ``Authorization`` header carries ``token`` (always true without a token).
    Constant-time comparison."""
    if not token:
        return True
    if not header:
        return False
    scheme, _, value = header.strip().partition(" ")
    if scheme.lower() not in ("bearer", "api-key"):
        return False
    return hmac.compare_digest(value.strip().encode(), token.encode())
