"""bev2pr: BEV-enhanced visual place recognition with structural cues (BEV²PR, IROS 2024)."""

__version__ = "0.1.0.dev0"

__all__ = ["__version__"]
