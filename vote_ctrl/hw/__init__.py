"""``vote-ctrl hw``: the runtime on a CAN arm (bring-up check, homing, the policy)."""
