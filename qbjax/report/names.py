"""Display names: controllers and the uncertain factors as the figures and tables print them."""

from __future__ import annotations

from collections.abc import Sequence

NAMES = {"flc": "FLC", "flc_att": "FLC (attitude loop)", "smc": "SMC", "bsc": "BSC",
         "pftc": "PFTC", "aftc": "AFTC", "aftc_oracle": "AFTC (oracle)"}
"""Display names of the registered controllers (others print their label upper-cased)."""


FACTOR_NAMES = {
    "p_m": "mass m", "p_Jx": "inertia Jx", "p_Jy": "inertia Jy", "p_Jz": "inertia Jz",
    "p_l": "arm l", "p_Ka": "PWM gain Ka", "p_omega_act": "actuator ω", "p_c": "yaw gain c",
    "p_Jr": "rotor inertia Jr", "p_dx": "drag dx", "p_dy": "drag dy", "p_dz": "drag dz",
    "p_dtheta": "drag dθ", "p_dphi": "drag dφ", "p_dpsi": "drag dψ", "p_F_max": "F max",
    "p_g": "gravity g", "noise_delay": "sensor delay", "dist_gyro_mean": "gyro Ω mean",
    "dist_gyro_amp": "gyro Ω amplitude", "dist_gyro_freq": "gyro Ω frequency",
    "dist_gyro_phase": "gyro Ω phase", "fault_k": "fault magnitude k",
    "fault_onset": "fault onset", "fault_ramp": "fault ramp", "fault_period": "fault period",
    "fault_duty": "fault duty",
}
"""Rollouts factor column -> the name a figure prints (others print the column name)."""


def display_names(labels: Sequence[str]) -> dict[str, str]:
    return {lab: NAMES.get(lab, lab.upper()) for lab in labels}
