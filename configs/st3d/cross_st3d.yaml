# ST3D: source pretraining, then self-training on the unlabelled target (self_train.yaml), with
# labelled source batches mixed in (SRC, as configs/st3d/st3d.yaml says why).
_BASE_CONFIG_: cross_base.yaml
PRETRAIN_METHOD: source
SELF_TRAIN:
    _BASE_CONFIG_: self_train.yaml
    SRC: {USE_DATA: True, USE_GRAD: True, LOSS_WEIGHT: 1.0}
