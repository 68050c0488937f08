"""mpf_ros: visual place recognition by Multi-Process Fusion (Hausler et al., RA-L 2019)."""

import os as _os

# PyTorch's OpenMP workers spin for a long time after each parallel region (GNU libgomp's
# default), which on a 2-core robot computer steals the cores from the NumPy/OpenCV matching
# that follows every CNN forward pass (measured: 7.8 ms instead of 1.8 ms of matching at
# N = 1000). A short spin keeps the CNN as fast and frees the cores. Only applies when torch
# is imported after mpf_ros; a value the user set wins.
_os.environ.setdefault('GOMP_SPINCOUNT', '20000')

__version__ = '0.1.0'
