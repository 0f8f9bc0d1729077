"""Documented defaults of `iaao-twin capture`, importable without numpy/sapien so --help stays fast."""

VIEWS = 64
RESOLUTION = 512
FOV_DEG = 45.0
MISALIGN_DEFAULT_DEG = 30.0  # --misalign without a value: rotation about z up to this angle ...
MISALIGN_TRANSLATION_FRACTION = 0.1  # ... plus a horizontal translation up to this x the object's size
