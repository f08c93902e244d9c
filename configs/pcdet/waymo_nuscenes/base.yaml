# Waymo (64-beam top LiDAR, v1.0 as the paper) -> nuScenes (32-beam HDL-32E), paper Table 3.
# Algorithm 1 on the two profiles: Eq. 2 gives 16 equivalent beams, so the stages are
# 64 -> 32 -> 16* (half the points per beam), the official recipe's 64, 32, 16^.
# 30 epochs a stage, as ST3D's and the official repo's Waymo -> nuScenes source configs.
# Evaluation: ST3D's test.py on the ST3D config's DATA_CONFIG_TAR (nuScenes val, Car = Vehicle,
# KITTI-style BEV / 3-D AP); the adapter evaluates no stage.
_BASE_CONFIG_: ../lidar_distill.yaml

LIDAR_DISTILL:
    SOURCE_PROFILE: waymo_top
    TARGET_PROFILE: nuscenes_hdl32e
    STAGE_EPOCHS: 30
