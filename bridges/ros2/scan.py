"""Range readings from a ``sensor_msgs/LaserScan``, in the base frame (pure numpy, no rclpy).

The task wants the distance from the base's centre in a few body-frame directions. A laser
mounted off-centre (``scan_x``, ``scan_y``, ``scan_yaw``: tf2 is not installable from the
Python wheels, so the mounting comes from the config) sees from elsewhere: every beam's hit
point is moved into the base frame, and each direction takes the beam whose hit point lies
nearest to it in bearing, reporting that point's distance from the centre.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np


def scan_ranges(
    scan: Any,
    angles: tuple[float, ...],
    limit: float,
    mount: tuple[float, float, float] = (0.0, 0.0, 0.0),
) -> tuple[float, ...]:
    """Distances from the base centre along ``angles`` (body frame), capped at ``limit``.

    ``mount`` is the laser frame's ``(x, y, yaw)`` in the base frame. A direction no beam
    covers (outside the field of view), or whose beam has an invalid reading (NaN, inf,
    outside ``range_min``..``range_max``), reports ``limit``: nothing seen."""
    ranges = np.asarray(scan.ranges, dtype=float)
    if not ranges.size or scan.angle_increment == 0:
        return tuple(limit for _ in angles)
    valid = np.isfinite(ranges) & (ranges >= scan.range_min) & (ranges <= scan.range_max)
    r = np.where(valid, ranges, limit)
    mx, my, myaw = mount
    beam = myaw + scan.angle_min + scan.angle_increment * np.arange(ranges.size)
    px, py = mx + r * np.cos(beam), my + r * np.sin(beam)
    bearing = np.arctan2(py, px)
    distance = np.minimum(np.hypot(px, py), limit)
    tolerance = abs(scan.angle_increment)  # within a beam's spacing, else outside the view
    out = []
    for angle in angles:
        error = np.abs((bearing - angle + math.pi) % (2 * math.pi) - math.pi)
        i = int(np.argmin(error))
        out.append(float(distance[i]) if error[i] <= tolerance and valid[i] else limit)
    return tuple(out)
