# ST3D self-training on KITTI thinned to a pseudo low-beam sensor: the blocks that
# `st3d-ld patch ST3D_DIR --kitti-configs` adds to the Car-only copy of the checkout's own
# cfgs/kitti_models/<detector>.yaml, written as tools/cfgs/kitti-ld_models/<detector>_st3d_<mode>.yaml
# (docs/st3d_integration.md, "KITTI 64 -> 32, 32*, 16, 16*"). ST3D ships no KITTI -> KITTI
# self-training config: its own are cross-dataset (da-waymo-kitti_models, ...).
#
# DATA_CONFIG_TAR is KITTI again, read from the thinned copy that `st3d-ld beams downsample
# data/kitti --mode <mode> --output data/kitti_<mode>` writes (scans thinned, ImageSets, calib,
# labels, images, planes and pcdet's kitti_infos_*.pkl linked). The writer starts it from the
# model's own DATA_CONFIG without its augmentation (same _BASE_CONFIG_, point-cloud range and
# voxelisation, so the target's grid is the one the model is built for) and applies this block
# over it. ST3D's train.py then self-trains on its train split and evaluates on its val split,
# and test.py evaluates any checkpoint (the source model, the LD student) on it: the paper's
# "KITTI val thinned to the target mode". {mode} in DATA_PATH is the file's mode (32, 32s, 16, 16s).
#
# SELF_TRAIN and OPTIMIZATION follow ST3D's da-waymo-kitti_models/secondiou_st3d/
# secondiou_st3d_car.yaml (the paper's ST3D on a KITTI target, Car): score bands 0.6 / 0.2,
# pseudo labels at epoch 0 and every 2 epochs, memory ensemble (consistency) with voting,
# curriculum augmentation (scale 1.1), 30 epochs of adam_onecycle at 0.0015.
DATA_CONFIG_TAR:
    DATA_PATH: '../data/kitti_{mode}'
    TARGET: True
    FOV_POINTS_ONLY: True
    USE_PSEUDO_LABEL: True
    DATA_AUGMENTOR:
        # no ground-truth sampling: its database holds 64-beam objects
        DISABLE_AUG_LIST: ['placeholder']
        AUG_CONFIG_LIST:
            - NAME: random_object_scaling
              SCALE_UNIFORM_NOISE: [0.95, 1.05]
            - NAME: random_object_rotation
              ROT_PROB: 0.8
              ROT_UNIFORM_NOISE: [-0.38539816, 0.38539816]
            - NAME: random_world_flip
              ALONG_AXIS_LIST: ['x']
            - NAME: random_world_rotation
              WORLD_ROT_ANGLE: [-0.78539816, 0.78539816]
            - NAME: random_world_scaling
              WORLD_SCALE_RANGE: [0.95, 1.05]

OPTIMIZATION:
    NUM_EPOCHS: 30
    OPTIMIZER: adam_onecycle
    LR: 0.0015
    WEIGHT_DECAY: 0.01
    MOMENTUM: 0.9
    MOMS: [0.95, 0.85]
    PCT_START: 0.4
    DIV_FACTOR: 10
    DECAY_STEP_LIST: [35, 45]
    LR_DECAY: 0.1
    LR_CLIP: 0.0000001
    LR_WARMUP: False
    WARMUP_EPOCH: 1
    GRAD_NORM_CLIP: 10

SELF_TRAIN:
    SRC:
        USE_DATA: False
        USE_GRAD: False
        LOSS_WEIGHT: 1.0
    TAR:
        USE_DATA: True
        LOSS_WEIGHT: 1.0
    SCORE_THRESH: [0.6]
    NEG_THRESH: [0.2]
    UPDATE_PSEUDO_LABEL: [0]
    UPDATE_PSEUDO_LABEL_INTERVAL: 2
    INIT_PS: None
    PROG_AUG:
        ENABLED: True
        UPDATE_AUG: [5, 10, 20, 25]
        SCALE: 1.1
    MEMORY_ENSEMBLE:
        ENABLED: True
        NAME: consistency_ensemble
        IOU_THRESH: 0.1
        NMS_CONFIG:
            NMS_TYPE: nms_gpu
            MULTI_CLASSES_NMS: False
            NMS_PRE_MAXSIZE: 512
            NMS_POST_MAXSIZE: 100
            NMS_THRESH: 0.1
        MEMORY_VOTING:
            ENABLED: True
            IGNORE_THRESH: 2
            RM_THRESH: 3
