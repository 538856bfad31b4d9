"""Depth annotators: sensor depth pass-through (sensor), stereo SGBM (stereo), monocular Depth Anything (mono).

All write ``depth`` (depth16: metres, 0 = invalid / hole). Monocular predictions are made
metric by a robust least-squares fit against sparse metric depth (the sensor's, or
another depth annotation): scale and shift in disparity space for relative models,
scale only for metric models. metrics.py scores a depth map against ground truth.
"""

DEPTH_OUT = {"depth": {"codec": "depth16"}}
