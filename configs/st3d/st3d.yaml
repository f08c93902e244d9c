# ST3D: source pretraining, then self-training on the unlabelled 16* target (base.yaml) with
# ST3D's SELF_TRAIN block (self_train.yaml) and its SRC option on: each step also trains on a
# labelled source batch (ST3D++'s source-assisted self-training), which keeps the model from
# drifting on its own pseudo labels (docs/self_training.md, "Source batches").
_BASE_CONFIG_: base.yaml
PRETRAIN_METHOD: source
SELF_TRAIN:
    _BASE_CONFIG_: self_train.yaml
    SRC: {USE_DATA: True, USE_GRAD: True, LOSS_WEIGHT: 1.0}
