# KITTI 64 -> 32, 32*, 16, 16*: single-dataset adaptation, paper Table 4. The target is KITTI
# itself, its scans thinned to the last stage's mode, so a leaf names its STAGES; evaluation is on
# KITTI val thinned the same way (moderate Car AP: ST3D's test.py with the _st3d_<mode>.yaml
# below; the adapter evaluates no stage). 80 epochs a stage, as ST3D's kitti_models.
# The ST3D configs are the Car-only ones `st3d-ld patch ST3D_DIR --kitti-configs` writes
# (cfgs/kitti-ld_models/<detector>_car.yaml and _st3d_<mode>.yaml), like the paper's figures and
# the official *_car.yaml: ST3D's own kitti_models are 3-class. Ground-truth sampling is off
# there: its database holds 64-beam objects that would be pasted into the thinned scans.
_BASE_CONFIG_: ../lidar_distill.yaml

LIDAR_DISTILL:
    SOURCE_PROFILE: kitti_hdl64e
    STAGE_EPOCHS: 80
