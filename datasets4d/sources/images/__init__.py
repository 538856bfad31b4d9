"""Image sequences: frame folders, TUM RGB-D, color/depth/pose layouts, calibration files."""
