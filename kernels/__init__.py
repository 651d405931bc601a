# robotic-cbct's 'kernels' package (import cbct looks for this line to tell it from another distribution's 'kernels')
"""Warp kernels: pure functions of arrays and small structs. Geometry maths, batching and device choice live in cbct/."""
