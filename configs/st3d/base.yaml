# Self-training and its baselines on the simulator's KITTI-like set (the paper's single-dataset
# setting, 64 -> 16*): a 64-beam HDL-64E-like source and, as the unlabelled target, the same
# kind of frames thinned to 16* by the beam toolkit (DATA_CONFIG_TAR.PSEUDO_BEAMS): its train
# split for self-training, its val split for evaluation. The leaves name their pretraining
# (PRETRAIN_METHOD, the default of --pretrain) and whether ST3D's SELF_TRAIN follows:
#   source_only.yaml (direct transfer), st3d.yaml, ld.yaml, ld_st3d.yaml
# SN needs a size gap between the domains, which this setting lacks: see cross_*.yaml.
#   st3d-ld simulate --preset kitti_like --size default
#   st3d-ld train --cfg_file configs/st3d/st3d.yaml
# Epochs are cut for 2 CPU cores (docs/self_training.md gives the timings).
_BASE_CONFIG_: ../ld/sim_kitti_16s.yaml

# The IoU branch (ST3D's SECOND-IoU idea) for every row, so pseudo labels can be scored by it.
MODEL:
    DENSE_HEAD:
        USE_IOU_BRANCH: True
        LOSS_CONFIG:
            LOSS_WEIGHTS: {
                'cls_weight': 1.0,
                'loc_weight': 2.0,
                'dir_weight': 0.2,
                'iou_weight': 1.0,
                'code_weights': [1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0]
            }
    POST_PROCESSING:
        NMS_CONFIG:
            SCORE_TYPE: weighted_iou_cls    # ST3D: iou; cls for a detector without the branch
            SCORE_WEIGHTS: {'cls': 0.5, 'iou': 0.5}

OPTIMIZATION:
    NUM_EPOCHS: 6                 # source pretraining (direct transfer)

LIDAR_DISTILL:
    STAGE_EPOCHS: [6, 3, 3]       # teacher D0 (= the source model), then 32 and 16*

# The unlabelled target, ST3D's key. Labels of its train split are never read.
DATA_CONFIG_TAR:
    _BASE_CONFIG_: ../dataset_configs/sim_kitti.yaml
    DATA_PATH: data/sim/kitti_like/default/source
    PSEUDO_BEAMS: {SOURCE_PROFILE: kitti_hdl64e, MODE: '16*', BEAM_LABELS: ring}
    DATA_AUGMENTOR:
        # object-level ops off on the target, as ST3D's own Waymo -> nuScenes config has them
        # (its da_nuscenes_dataset.yaml): they move the points inside each pseudo box, and a
        # pseudo box off by decimetres leaves part of its car behind (docs/self_training.md,
        # "What keeps self-training from undoing the student")
        DISABLE_AUG_LIST: ['random_object_scaling', 'random_object_rotation']
        AUG_CONFIG_LIST:          # ST3D's target list; flips along x only (front-view data)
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
              WORLD_SCALE_RANGE: [0.97, 1.03]
