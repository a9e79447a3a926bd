"""Plausible SI values for every frame of the contract, shared by the CAN tests."""

NOMINAL: dict[str, dict[str, float]] = {
    "INS_Pose": {"x_m": 120.5, "y_m": -3.25},
    "INS_Motion": {"yaw_rad": 0.05, "vx_mps": 15.0, "vy_mps": 0.1, "yaw_rate_radps": 0.02},
    "DRIVER_Input": {"delta_d_rad": 0.01, "torque_d_nm": 150.0},
    "PERCEPTION_ObstacleCentre": {"obstacle_x_m": 160.0, "obstacle_y_m": 0.0, "obstacle_valid": 1, "obstacle_id": 7},
    "PERCEPTION_ObstacleShape": {
        "obstacle_yaw_rad": 0.0, "obstacle_a_m": 8.0, "obstacle_b_m": 5.0, "obstacle_valid": 1, "obstacle_id": 7,
    },
    "PERCEPTION_ObstacleMotion": {"obstacle_vx_mps": 12.5, "obstacle_vy_mps": 0.0, "obstacle_valid": 1, "obstacle_id": 7},
    "ESC_Friction": {"friction_mu": 0.85, "friction_valid": 1},
    "OPERATOR_Arming": {"enable_request": 1},
    "SBW_Feedback": {"delta_f_actual_rad": 0.01, "sbw_status": 1},
    "REACHSTEER_Command": {"delta_f_cmd_rad": -0.05, "cmd_active": 1, "gamma": 0.4},
    "REACHSTEER_Status": {
        "mode": 2, "shield_active": 0, "fault_bits": 0, "compute_time_s": 0.000412, "overrun_count": 0,
    },
    "REACHSTEER_Authority": {"v_h": -3.5, "q_h_driver": -2.0, "caa": 0.31, "cai": 0.57},
}

INPUTS = (
    "DRIVER_Input",
    "ESC_Friction",
    "INS_Motion",
    "INS_Pose",
    "OPERATOR_Arming",
    "PERCEPTION_ObstacleCentre",
    "PERCEPTION_ObstacleMotion",
    "PERCEPTION_ObstacleShape",
    "SBW_Feedback",
)
CONTROLLER_FRAMES = ("REACHSTEER_Authority", "REACHSTEER_Command", "REACHSTEER_Status")


def crc8_sae_j1850_bitwise(data: bytes) -> int:
    """Bit-at-a-time CRC-8/SAE-J1850 written from the parameters, independent of the codec's table."""
    crc = 0xFF
    for byte in data:
        crc ^= byte
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1D) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
    return crc ^ 0xFF
