# PointPillars, KITTI 64 -> 16*: LiDAR Distillation, then ST3D self-training on KITTI thinned to 16* with
# the config that `st3d-ld patch ST3D_DIR --kitti-configs` writes into the checkout.
_BASE_CONFIG_: pointpillar_ld_16s.yaml
ST3D_BASE: cfgs/kitti-ld_models/pointpillar_st3d_16s.yaml
PAPER_RESULT: null  # the official repo publishes no KITTI LD + ST3D result
