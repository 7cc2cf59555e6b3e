"""What every side of handle-acq shares: the error tree, the wire protocol and its key names, the Zenoh configuration, and the session/run folder layout.

The lowest layer: it imports nothing of the project (docs/architecture.md).
"""
