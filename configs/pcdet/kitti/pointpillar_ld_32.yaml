# PointPillars, KITTI 64 -> 32 (moderate Car AP on KITTI val thinned to 32).
_BASE_CONFIG_: base.yaml
ST3D_BASE: cfgs/kitti-ld_models/pointpillar_car.yaml
PRETRAIN_ST3D_CFG: cfgs/kitti-ld_models/pointpillar_car.yaml
LIDAR_DISTILL:
    STAGES: ['32']
PAPER_RESULT: {AP_BEV: 82.22, AP_3D: 70.15}
