# ST3D's SELF_TRAIN block (its secondiou_st3d_car.yaml), the schedule cut to 3 epochs for 2 CPU
# cores: pseudo labels at epochs 0 and 2, curriculum steps at 1 and 2. Included by the st3d
# configs as SELF_TRAIN: {_BASE_CONFIG_: self_train.yaml}; keys in docs/self_training.md.
SCORE_THRESH: [0.6]
NEG_THRESH: [0.2]
UPDATE_PSEUDO_LABEL: [0]
UPDATE_PSEUDO_LABEL_INTERVAL: 2
INIT_PS: None
SRC:
    USE_DATA: False
    USE_GRAD: False
    LOSS_WEIGHT: 1.0
    PSEUDO_BEAMS: null        # ours: the source batches thinned to a stage ({SOURCE_PROFILE, MODE, BEAM_LABELS})
TAR:
    USE_DATA: True
    LOSS_WEIGHT: 1.0

PROG_AUG:
    ENABLED: True
    UPDATE_AUG: [1, 2]        # ST3D: [5, 10, 20, 25] of 30 epochs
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

# Ours: what replaces OPTIMIZATION for the self-training (ST3D keeps it in its own config).
OPTIMIZATION:
    NUM_EPOCHS: 3             # ST3D: 30
    LR: 0.0015

# Ours: bands read off the labelling model's precision on the labelled source val split
# (DATA_CONFIG's test split, never a thinned copy) instead of SCORE_THRESH / NEG_THRESH above:
# SCORE_THRESH where POSITIVE_PRECISION of the detections above are right (BEV IoU >= MATCH_IOU
# with a labelled box), NEG_THRESH where NEGATIVE_PRECISION are (docs/self_training.md).
CALIBRATE_BANDS:
    ENABLED: False
    POSITIVE_PRECISION: 0.8
    NEGATIVE_PRECISION: 0.4
    MATCH_IOU: 0.5
