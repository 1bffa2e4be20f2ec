"""Pure pose mathematics for guiding a device to a target pose (no web framework, no I/O)."""
