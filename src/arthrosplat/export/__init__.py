"""``arthrosplat export``: a finished run's model as PLY or SPZ, its map as a COLMAP dataset."""

from arthrosplat.export.core import FORMATS, ExportRequest, export

__all__ = ["FORMATS", "ExportRequest", "export"]
