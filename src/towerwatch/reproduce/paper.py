"""The seed paper's published figures, for side-by-side comparison (values as printed)."""

from __future__ import annotations

from typing import Any

OBSTACLE_HEIGHT_M = 1.72
POLE_HEIGHT_M = 3.0

# Table 1: distances between checkerboard corners reconstructed after checkerboard calibration.
TABLE1_PAIRS = ("P1-P2", "P2-P3", "P3-P6", "P1-P4", "P4-P5", "P5-P6")
TABLE1_RECONSTRUCTED_M = (23.8727, 9.8854, 0.6901, 18.8052, 32.8911, 19.3474)
TABLE1_REAL_M = (2.0, 2.0, 3.0, 3.0, 2.0, 2.0)
TABLE1_AVERAGE_ERROR_M = 16.58

AREA_RATIO_PERCENT = {"checkerboard": 0.88, "poles": 27.72}

# Table 2: the 3 m pole measured at 5 positions after pole calibration.
TABLE2_HEIGHTS_M = (3.5731, 3.0711, 2.9596, 3.0572, 2.9448)
TABLE2_AVERAGE_ERROR_M = 0.1212

# Section 3.1 and Fig. 7: focal lengths before and after regulation; 9 calibrations.
FOCAL_BEFORE_PX = {"left": 5184.2, "right": 5088.2}
FOCAL_AFTER_PX = {"left": 5390.0, "right": 5395.1}
REGULATION_ITERATIONS = 9
REGULATION_FINAL_EPSILON_PX = 0.9

# Section 4.1: the alignment error H of Eq. 8.
H_BEFORE_REGULATION_M = 3.0395
H_AFTER_REGULATION_M = 0.2668
H_PARTIAL_M = 4.1326

# Table 3: the 1.72 m obstacle at 9 positions.
TABLE3: dict[str, dict[str, Any]] = {
    "before_f_regulation": {
        "heights_m": (1.5122, 1.7665, 1.4519, 1.3856, 1.4370, 1.4680, 1.4018, 1.4139, 1.4918),
        "me_percent": 13.90,
        "se_m": 0.26,
    },
    "after_f_regulation": {
        "heights_m": (1.5356, 1.7807, 1.5207, 1.4755, 1.5647, 1.6483, 1.5789, 1.5872, 1.7603),
        "me_percent": 6.64,
        "se_m": 0.15,
    },
    "partial_two_point": {
        "heights_m": (1.9649, 1.6051, 1.7990, 1.3906, 1.4992, 1.5909, 1.7014, 2.1357, 1.7055),
        "me_percent": 0.57,
        "se_m": 0.22,
    },
    "gcs_one_point": {
        "heights_m": (1.7833, 1.5455, 1.5985, 1.8207, 1.7057, 1.7160, 2.0160, 1.8767, 1.6046),
        "me_percent": 10.46,
        "se_m": 0.21,
    },
    "partial_one_point": {
        "heights_m": (1.9514, 2.0534, 2.3350, 2.1420, 2.1870, 2.3385, 1.8586, 1.7560, 1.7253),
        "me_percent": 18.52,
        "se_m": 0.39,
    },
}

# Eq. 9: E = a exp(-b x), x the distribution-area ratio in percent.
EQ9 = {"a": 65.08, "b": 0.2051}
PARTIAL_AREA_22_ERROR_M = 0.14
