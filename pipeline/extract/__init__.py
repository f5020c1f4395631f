"""Mesh extraction from unsigned distance fields (DCUDF)."""

from pipeline.extract.cut import CutSettings
from pipeline.extract.dcudf import DEFAULT_ISO, ExtractResult, extract_mesh
from pipeline.extract.optimise import ShrinkSchedule

__all__ = ["DEFAULT_ISO", "CutSettings", "ExtractResult", "ShrinkSchedule", "extract_mesh"]
