"""The service: the supervisor on the wire (docs/protocol.md).

`protocol` (every message, parsed and built), `session` (a stream of states to feedback: what
the daemon and replay share), `daemon` (`cep-supervisor serve` over Zenoh), `client` (for
agent processes), `transport` (Zenoh configuration), `recording` (MCAP), `replay`, and
`timeline` (Rerun; the `viz` extra). Imports the engine and the language, never the adapters.
"""
