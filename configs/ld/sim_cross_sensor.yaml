# LiDAR Distillation across sensors on the simulator's waymo_to_nuscenes preset: a 64-beam
# Waymo-top-like source, a 32-beam wide-VFOV nuScenes-like target. Eq. 2 gives the target 16
# equivalent beams, Algorithm 1 the stages 64 -> 32 -> 16* (st3d-ld beams plan --source waymo_top
# --target nuscenes_hdl32e). Every stage is evaluated on the real (simulated) target val split.
#   st3d-ld simulate --preset waymo_to_nuscenes --size default
#   st3d-ld train --cfg_file configs/ld/sim_cross_sensor.yaml
_BASE_CONFIG_: sim_kitti_16s.yaml

DATA_CONFIG:
    DATA_PATH: data/sim/waymo_to_nuscenes/default/source

LIDAR_DISTILL:
    SOURCE_PROFILE: waymo_top
    TARGET_MODE: null
    TARGET_PROFILE: nuscenes_hdl32e
    TARGET_DATA_PATH: data/sim/waymo_to_nuscenes/default/target
    # the target's sensor sits 0.26 m lower (the profiles' MOUNT_HEIGHT_M: nuscenes_hdl32e 1.84,
    # waymo_top 2.1): its frames are moved down so that the ground lies where the source's does,
    # as ST3D's SHIFT_COOR [0, 0, 1.8] moves nuScenes' frames to Waymo's ground-level origin
    # (a mounting height, not a target label); configs/st3d/cross_base.yaml shifts the same
    TARGET_SHIFT_COOR: [0.0, 0.0, -0.26]
