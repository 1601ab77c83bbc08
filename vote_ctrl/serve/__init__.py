"""vote-ctrl serve: our policies to other stacks over the openpi and OpenVLA protocols."""
