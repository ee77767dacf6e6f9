"""Adapters: the programs on the agent side of the wire protocol (SPEC 2)."""
