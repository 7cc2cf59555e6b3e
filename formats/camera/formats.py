"""The camera formats' entry in :data:`formats.FORMATS` (writer, reader and ``validate`` by kind)."""

from .files import validate
from .mcap_frames import FramesMcapWriter
from .mcap_read import FramesMcapReader
from .xml_index import FramesXmlReader, FramesXmlWriter

__all__ = ["FramesMcapReader", "FramesMcapWriter", "FramesXmlReader", "FramesXmlWriter", "validate"]
