"""modest-bench: learning to detect mobile objects from repeated LiDAR traversals (MODEST, CVPR 2022)."""

__version__ = "0.1.0"
