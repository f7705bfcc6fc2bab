"""The Create 3's IR obstacle sensors: where they sit, what a reading means (issue 22).

The LiDAR's plane is 0.193 m over the floor, so what stands lower (the chairs' five-star bases,
2–7 cm high, the one thing the LiDAR arm still drove into: ``results/nav/driven/contacts.md``)
is not in the scan. Every TurtleBot 4 stands on a Create 3, whose bumper carries seven IR
proximity sensors at 5.2 cm, published together on ``/ir_intensity``
(``irobot_create_msgs/msg/IrIntensityVector``, 62 Hz). The collision monitor and the range term
take their returns as obstacle points beside the scan's.

Geometry: the Create 3's own ``/tf_static`` as a TurtleBot 4 publishes it (``base_link`` →
``ir_intensity_*``; ``base_link`` on the floor, x forward, y left): each sensor's (x, y) on the
bumper and its heading, ``yaw = 2 atan2(q_z, q_w)`` of its rotation, rounded to 0.1 mm and 1 mrad.

Reading: iRobot's own Gazebo plugin (``irobot_create_gazebo_plugins``,
``gazebo_ros_ir_intensity_sensor.cpp``) models a reading as ``A exp(−B d)`` of the distance d to
the nearest surface in the sensor's rays, d capped at its range: A depends on the surface's
colour ("as high as 3500"), B ≈ 26.83 /m "from the experiments"; it takes A = 3500 and a range of
2e / B ≈ 0.20 m, so a clear sensor reads ~15 (a real one reads under 7 in the open and
160–220 at 0.1 m, close to 3500 e^(−2.68) = 240). The twin takes the same model. Read back, a
value v above the clear level gives d = ln(A / v) / B: the distance a white surface would be at.
A darker surface reflects less and lies nearer than that, which a real robot's monitor should
allow for with a wider stop margin; the twin's surfaces all reflect as white.
"""

from __future__ import annotations

import math

import numpy as np

# name, x (m), y (m), yaw (rad) in base_link, left to right (IrIntensityVector's usual order)
SENSORS: tuple[tuple[str, float, float, float], ...] = (
    ("ir_intensity_side_left", 0.0946, 0.1473, 1.000),
    ("ir_intensity_left", 0.1414, 0.1030, 0.629),
    ("ir_intensity_front_left", 0.1654, 0.0573, 0.333),
    ("ir_intensity_front_center_left", 0.1748, 0.0081, 0.046),
    ("ir_intensity_front_center_right", 0.1700, -0.0417, -0.240),
    ("ir_intensity_front_right", 0.1478, -0.0937, -0.564),
    ("ir_intensity_right", 0.0805, -0.1554, -1.092),
)
NAMES = tuple(s[0] for s in SENSORS)
GEOMETRY = np.asarray([s[1:] for s in SENSORS], np.float64)  # (7, 3): x, y, yaw of each
GEOMETRY.setflags(write=False)
HEIGHT = 0.052  # m over the floor, every sensor
PEAK = 3500.0  # A: a white surface at the window
DECAY = 26.831568  # B, 1/m
RANGE = 2 * math.e / DECAY  # m, ~0.203: the plugin's range, where a clear sensor's 15 comes from
CLEAR = PEAK * math.exp(-DECAY * RANGE)  # ~15: what a sensor reads with nothing in range
# a reading at or under this is nothing: the clear level with room for noise (a real robot's
# clear sensors read under 7, the twin's 15)
FLOOR = 2 * CLEAR
MAX_VALUE = 32767  # IrIntensity.value is an int16


def value(distance: np.ndarray) -> np.ndarray:
    """The reading A e^(−B d) of a white surface at ``distance`` m (capped at the range)."""
    d = np.minimum(np.asarray(distance, np.float64), RANGE)
    return PEAK * np.exp(-DECAY * np.maximum(d, 0.0))


def distance(values: np.ndarray) -> np.ndarray:
    """(N,) m to a white surface for each reading; +inf where it reads nothing (≤ ``FLOOR``,
    or −1: the sensor was not reported)."""
    v = np.asarray(values, np.float64)
    out = np.full(v.shape, np.inf)
    hit = v > FLOOR
    out[hit] = np.log(PEAK / np.minimum(v[hit], PEAK)) / DECAY
    return out


def points(values: np.ndarray) -> np.ndarray:
    """(K, 2) the readings' returns in the base frame (x forward, y left), m: each sensor that
    reads something, at its distance along its heading."""
    d = distance(values)
    if d.shape != (len(SENSORS),):
        raise ValueError(f"values must hold {len(SENSORS)} readings, got shape {d.shape}")
    hit = np.isfinite(d)
    g, r = GEOMETRY[hit], d[hit]
    return np.stack([g[:, 0] + r * np.cos(g[:, 2]), g[:, 1] + r * np.sin(g[:, 2])], axis=1)
