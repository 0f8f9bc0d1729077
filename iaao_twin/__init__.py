"""iaao-twin: digital twins of articulated objects from two-state multi-view RGB-D."""

__version__ = "0.1.0"
