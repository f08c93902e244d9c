# The main job, `st3d-ld run`: the paper's single-dataset setting, KITTI-like 64 -> 16*, one seed,
# direct transfer / ST3D / LD / LD + ST3D in one table. Sized for <= 20 minutes on 2 free CPU
# cores from a fresh clone, the venv (about 2 min) and simulating the `small` kitti_like preset
# (300 + 100 frames, about 2 min) included: a source model that reaches AP_3D R40 moderate >= 40
# on its own val (20 epochs; 15 gave about 30, docs/training.md), two epochs per LD stage and one
# pseudo-label update over the whole target train split. The COST rates are seconds per frame
# measured on 2 free cores (they only feed the step headers' estimates).
# `st3d-ld run --methods source_val oracle` adds the source model on its own val split and the
# target oracle to the same output (docs/main_job.md).
DESCRIPTION: KITTI-like 64 -> 16*, CPU-sized (the small kitti_like preset)
SIM_SIZE: small
SETTINGS: [kitti_16s]
METHODS: [direct, st3d, ld, ld_st3d]
SEEDS: [0]
FRAMES: {SOURCE_TRAIN: null, TARGET_TRAIN: null, VAL: null}   # null: every frame of the split
EPOCHS: {SOURCE: 20, LD_STAGE: 2, SELF_TRAIN: 2, ORACLE: 20}
BATCH_SIZE: 4
SET:
  # the ROI sampler's rotated NMS: 128 proposals (the paper: 9000 -> 512) still cover the 128
  # ROIs it samples per frame
  LIDAR_DISTILL.DISTILL.NMS_PRE_MAXSIZE: 1024
  LIDAR_DISTILL.DISTILL.NMS_POST_MAXSIZE: 128
STEP_SET:
  # a short stage fine-tunes the student initialised from its teacher: the source model's
  # from-scratch peak LR (0.003) knocks it off (measured at 71d6063: 16* AP_3D 1.0 at 1 epoch)
  ld: {OPTIMIZATION.LR: 0.001}
  # pseudo-label bands read off the labelling model on the labelled source val split
  # (SELF_TRAIN.CALIBRATE_BANDS, docs/self_training.md): ST3D's 0.6 / 0.2 fit a GPU-trained
  # SECOND-IoU, and the source model and the LD student score differently. No target label.
  st3d: {SELF_TRAIN.CALIBRATE_BANDS.ENABLED: True}
  # self-training keeps ST3D's ratio to the LR that trained its starting model: ST3D self-trains
  # at 0.0015 a detector trained at 0.003 (half), so the LD student, fine-tuned at 0.001 above,
  # at 0.0005 (docs/main_job.md, LD + ST3D against LD)
  ld_st3d: {SELF_TRAIN.CALIBRATE_BANDS.ENABLED: True, SELF_TRAIN.OPTIMIZATION.LR: 0.0005}
COST: {TRAIN: 0.08, DISTILL: 0.15, INFER: 0.05}
