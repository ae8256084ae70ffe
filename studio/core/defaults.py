"""Defaults shared by the builder, the CLI and the GUI (a light module: no numpy, no cv2)."""

DEFAULT_SHAPE_VARIANCE = 0.98
"""Shape variance a model keeps by default. 0.98 rather than 0.95: with ~20 training frames
a 95% model has 5-7 modes and loses part of the mouth's movement (on a real talking face
its gain-1.5 mouth opening varied only 1.19 times the source's, against 1.24 at 0.98;
docs/benchmarks.md, "Rendering and manipulation")."""
