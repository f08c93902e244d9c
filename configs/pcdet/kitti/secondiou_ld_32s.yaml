# SECOND-IoU, KITTI 64 -> 32* (moderate Car AP on KITTI val thinned to 32*).
_BASE_CONFIG_: base.yaml
ST3D_BASE: cfgs/kitti-ld_models/secondiou_car.yaml
PRETRAIN_ST3D_CFG: cfgs/kitti-ld_models/secondiou_car.yaml
LIDAR_DISTILL:
    STAGES: ['32*']
PAPER_RESULT: null  # the official repo publishes KITTI results for PointPillars only
