"""Remote policies: the openpi (websocket + msgpack) and OpenVLA (HTTP + json-numpy) protocols."""
