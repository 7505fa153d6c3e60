"""Shared multi-view geometry (pixels and K in the COLMAP convention everywhere)."""
