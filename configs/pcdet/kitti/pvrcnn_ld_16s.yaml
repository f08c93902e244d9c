# PV-RCNN, KITTI 64 -> 16* (moderate Car AP on KITTI val thinned to 16*).
_BASE_CONFIG_: base.yaml
ST3D_BASE: cfgs/kitti-ld_models/pvrcnn_car.yaml
PRETRAIN_ST3D_CFG: cfgs/kitti-ld_models/pvrcnn_car.yaml
LIDAR_DISTILL:
    STAGES: ['32', '16*']
PAPER_RESULT: null  # the official repo publishes KITTI results for PointPillars only
