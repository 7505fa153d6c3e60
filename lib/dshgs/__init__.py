"""DS-Hybrid GS: automatic static/dynamic reconstruction and decomposition from monocular video."""

__version__ = "0.1.0"
