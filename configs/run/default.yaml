# The main job, `st3d-ld run`: the paper's single-dataset setting, KITTI-like 64 -> 16*, one seed,
# direct transfer / ST3D / LD / LD + ST3D in one table. Sized for <= 20 minutes on 2 free CPU
# cores including simulating the `small` kitti_like preset (300 + 100 frames, about 2 min):
# short schedules, which the table's caption states. Measured step costs on 2 free cores (batch
# 4): a training step 1.2 s, a distillation step 2.1 s, a self-training step 2.0 s; the COST
# rates below are those, per frame (they only feed the step headers' estimates).
# `st3d-ld run --methods source_val oracle` adds the source model on its own val split and the
# target oracle to the same output (docs/main_job.md).
DESCRIPTION: KITTI-like 64 -> 16*, CPU-sized (the small kitti_like preset)
SIM_SIZE: small
SETTINGS: [kitti_16s]
METHODS: [direct, st3d, ld, ld_st3d]
SEEDS: [0]
FRAMES: {SOURCE_TRAIN: null, TARGET_TRAIN: 80, VAL: null}   # null: every frame of the split
EPOCHS: {SOURCE: 5, LD_STAGE: 1, SELF_TRAIN: 2, ORACLE: 5}
BATCH_SIZE: 4
SET:
  # the ROI sampler's rotated NMS: 128 proposals (the paper: 9000 -> 512) still cover the 128
  # ROIs it samples per frame
  LIDAR_DISTILL.DISTILL.NMS_PRE_MAXSIZE: 1024
  LIDAR_DISTILL.DISTILL.NMS_POST_MAXSIZE: 128
STEP_SET:
  # a short stage fine-tunes the student initialised from its teacher: the source model's
  # from-scratch peak LR (0.003) knocks it off (measured: 16* AP_3D 1.0 at 1 epoch, LR 0.003)
  ld: {OPTIMIZATION.LR: 0.001}
  # pseudo-label score bands for this short-trained model, whose scores top out near 0.6:
  # ST3D's 0.6 keeps almost no positives and self-training then unlearns cars. Measured on the
  # direct-transfer detections with benchmarks/bench_score_calibration.py (docs/main_job.md):
  # 81 % of boxes scored 0.4-0.5 hit a car (BEV IoU >= 0.5), 27 % at 0.3-0.4, 10 % at 0.2-0.3.
  st3d: {SELF_TRAIN.SCORE_THRESH: [0.4], SELF_TRAIN.NEG_THRESH: [0.2]}
  ld_st3d: {SELF_TRAIN.SCORE_THRESH: [0.4], SELF_TRAIN.NEG_THRESH: [0.2]}
COST: {TRAIN: 0.30, DISTILL: 0.52, INFER: 0.13}
