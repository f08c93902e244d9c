# `st3d-ld run --preset benchmark_long`: configs/run/benchmark.yaml's ladder at a longer schedule
# (the default presets, 400 source frames x 30 epochs), for a GPU; never run to the end here.
# Targets: the KITTI-like source thinned to 32, 32*, 16 and 16* (one source model shared by the
# four), and the cross-sensor pair Waymo-like 64 -> nuScenes-like 32. Rows: the source model on
# its own val, direct transfer, ST3D, LD, LD + ST3D and the oracle (trained with target labels),
# over three seeds. Writes docs/benchmark_long.md and docs/img/benchmark_long_<setting>.png.
# Cost on 2 free CPU cores from the COST rates below: about 3-4 h per seed (a GPU is far
# faster); steps resume, so it can run in pieces (--setting NAME, --seeds N).
DESCRIPTION: the LiDAR Distillation ladder on the simulator (the longer schedule)
SIM_SIZE: default
SETTINGS: [kitti_32, kitti_32s, kitti_16, kitti_16s, cross]
METHODS: [source_val, direct, st3d, ld, ld_st3d, oracle]
SEEDS: [0, 1, 2]
FRAMES: {SOURCE_TRAIN: 400, TARGET_TRAIN: 200, VAL: 200}
EPOCHS: {SOURCE: 30, LD_STAGE: 3, SELF_TRAIN: 4, ORACLE: 30}
BATCH_SIZE: 4
SET:
  LIDAR_DISTILL.DISTILL.NMS_PRE_MAXSIZE: 1024     # as configs/run/default.yaml
  LIDAR_DISTILL.DISTILL.NMS_POST_MAXSIZE: 128
STEP_SET:                                        # as configs/run/default.yaml
  ld: {OPTIMIZATION.LR: 0.001}
  st3d: {SELF_TRAIN.CALIBRATE_BANDS.ENABLED: True}
  ld_st3d: {SELF_TRAIN.CALIBRATE_BANDS.ENABLED: True, SELF_TRAIN.OPTIMIZATION.LR: 0.0005}
COST: {TRAIN: 0.08, DISTILL: 0.15, INFER: 0.05}
