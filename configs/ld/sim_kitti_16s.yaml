# LiDAR Distillation on the simulator's KITTI-like set (the paper's single-dataset setting): a
# 64-beam HDL-64E-like source, and as target its own val split thinned to 16* (16 beams, half the
# points per beam). Algorithm 1 toward 16*: teacher D0 on 64, students 32 then 16*.
#   st3d-ld simulate --preset kitti_like --size default
#   st3d-ld train --cfg_file configs/ld/sim_kitti_16s.yaml     (PRETRAIN_METHOD: lidar_distill)
_BASE_CONFIG_: ../models/pointpillar.yaml

PRETRAIN_METHOD: lidar_distill  # what `st3d-ld train` runs without --pretrain

DATA_CONFIG:
    DATA_PATH: data/sim/kitti_like/default/source

LIDAR_DISTILL:
    SOURCE_PROFILE: kitti_hdl64e
    TARGET_MODE: '16*'          # or TARGET_PROFILE: a sensor in configs/sensors/ (Eq. 2)
    TARGET_PROFILE: null
    STAGES: null                # an explicit list of modes overrides the plan, e.g. ['16*']
    STAGE_EPOCHS: [20, 10, 10]  # teacher D0, then each stage
    TEACHER_CKPT: null          # a trained source model skips stage 0
    TEACHER_MODE: null          # the mode TEACHER_CKPT was trained on (null: the full scan)
    INIT_STUDENT_FROM_TEACHER: True
    USE_MIMIC: True
    BEAM_LABELS: ring           # the simulator's ring sidecar, strict (docs/beams_labelling.md)
    OFFLINE_DIRS: null          # {'16*': folder from `st3d-ld beams downsample`} per mode
    TARGET_DATA_PATH: null      # null: evaluate on the source val split thinned to 16*
    DISTILL:
        LOSS_WEIGHT: 1.0
        MIMIC_REGION: roi
        GRID_SIZE: 7
        NMS_PRE_MAXSIZE: 9000
        NMS_POST_MAXSIZE: 512
        NMS_THRESH: 0.8
        ROI_PER_IMAGE: 128
        FG_RATIO: 0.5
        REG_FG_THRESH: 0.55
        CLS_BG_THRESH_LO: 0.1
        HARD_BG_RATIO: 0.8
