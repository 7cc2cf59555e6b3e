"""XDF, the Lab Streaming Layer's file format (what LabRecorder writes): a writer here;
files are read with pyxdf (importers/xdf.py)."""

from .writer import XdfStream, XdfWriter

__all__ = ["XdfStream", "XdfWriter"]
