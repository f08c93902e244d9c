# `st3d-ld run --preset benchmark`: the ladder of the paper's Tables 1-3 on the simulator, at the
# main job's CPU-sized schedule (configs/run/default.yaml: the small presets, 20 source epochs,
# two epochs per LD stage, two self-training epochs over every unlabelled target train frame,
# calibrated pseudo-label bands). Measured: 52 minutes for seed 0 on 2 cores (docs/benchmark.md),
# so about 1 h a seed. Targets: the KITTI-like source thinned to 32, 32*, 16 and 16* (one source
# model shared by the four), and the cross-sensor pair Waymo-like 64 -> nuScenes-like 32. Rows:
# the source model on its own val, direct transfer, ST3D, LD, LD + ST3D and the oracle (trained
# with target labels), over three seeds. Writes docs/benchmark.md and
# docs/img/benchmark_<setting>.png. Steps resume, so it can run in pieces (--setting NAME,
# --methods NAME, --seeds N); configs/run/benchmark_long.yaml is the longer schedule for a GPU.
DESCRIPTION: the LiDAR Distillation ladder on the simulator (the main job's CPU-sized schedule)
SIM_SIZE: small
SETTINGS: [kitti_32, kitti_32s, kitti_16, kitti_16s, cross]
METHODS: [source_val, direct, st3d, ld, ld_st3d, oracle]
SEEDS: [0, 1, 2]
FRAMES: {SOURCE_TRAIN: null, TARGET_TRAIN: null, VAL: null}   # null: every frame of the split
EPOCHS: {SOURCE: 20, LD_STAGE: 2, SELF_TRAIN: 2, ORACLE: 20}
BATCH_SIZE: 4
SET:                                             # as configs/run/default.yaml
  LIDAR_DISTILL.DISTILL.NMS_PRE_MAXSIZE: 1024
  LIDAR_DISTILL.DISTILL.NMS_POST_MAXSIZE: 128
STEP_SET:                                        # as configs/run/default.yaml, which says why
  ld: {OPTIMIZATION.LR: 0.001}
  st3d: {SELF_TRAIN.CALIBRATE_BANDS.ENABLED: True}
  ld_st3d: {SELF_TRAIN.CALIBRATE_BANDS.ENABLED: True, SELF_TRAIN.OPTIMIZATION.LR: 0.0005}
COST: {TRAIN: 0.08, DISTILL: 0.15, INFER: 0.05}
