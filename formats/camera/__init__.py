"""Encoded-frame recordings (cameras): the catalog's second kind of stream.

A camera run is two files, like every other run: ``<client>.mcap`` holds every
frame's bytes as ``foxglove.CompressedImage`` messages (Foxglove plays them),
``<client>.xml`` holds the per-frame index (t_ns, t_read_ns, seq, size, key
frame, CRC-32 of the bytes) that ties each frame to its bytes in the MCAP
(docs/format-xml.md, "Camera recordings"). Both are written incrementally and
handed to the OS at least every second.
"""

from .frames import CameraFooter, CameraHeader, EncodedFrame, FrameIndex, frame_crc

__all__ = ["CameraFooter", "CameraHeader", "EncodedFrame", "FrameIndex", "frame_crc"]
