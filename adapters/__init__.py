"""Adapters: the programs on the agent side of the wire protocol, and the reference task's
specifics (docs/architecture.md)."""
