"""The MCAP recording format (docs/format-mcap.md): writer, reader and validator.

Public surface: :mod:`formats.mcap.io` (``McapWriter``, ``McapReader``, ``validate``);
the other modules are its parts (records, scan, 64-bit seq, ROS 2 layouts).
"""
