# Self-training and its baselines across sensors on the simulator's waymo_to_nuscenes preset: a
# 64-beam Waymo-top-like source and a 32-beam wide-VFOV nuScenes-like target with smaller cars
# (the preset's CAR_SIZE_SHIFT). The leaves name their pretraining (PRETRAIN_METHOD) and whether
# SELF_TRAIN follows: cross_{source_only,sn,st3d,ld,ld_st3d,ld_sn}.yaml.
#   st3d-ld simulate --preset waymo_to_nuscenes --size default
#   st3d-ld train --cfg_file configs/st3d/cross_ld_st3d.yaml
_BASE_CONFIG_: ../ld/sim_cross_sensor.yaml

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
            SCORE_TYPE: weighted_iou_cls
            SCORE_WEIGHTS: {'cls': 0.5, 'iou': 0.5}

OPTIMIZATION:
    NUM_EPOCHS: 6

LIDAR_DISTILL:
    STAGE_EPOCHS: [6, 3, 3]

# ST3D's statistical normalisation: the target's mean car size minus the source's, [dl, dw, dh]
# (the preset's CAR_SIZE_SHIFT: target [0.7, 0.3, 0.17] - source [0.9, 0.45, 0.25]). Only the
# mean target size is used, as ST3D assumes it known.
SN:
    SIZE_RES: [-0.2, -0.15, -0.08]

DATA_CONFIG_TAR:
    _BASE_CONFIG_: ../dataset_configs/sim_kitti.yaml
    DATA_PATH: data/sim/waymo_to_nuscenes/default/target
    SHIFT_COOR: [0.0, 0.0, -0.26]  # LIDAR_DISTILL.TARGET_SHIFT_COOR's: the sensors' mounts
    DATA_AUGMENTOR:
        # object-level ops off on the target, as ST3D's own Waymo -> nuScenes config has them
        # (its da_nuscenes_dataset.yaml): they move the points inside each pseudo box, and a
        # pseudo box off by decimetres leaves part of its car behind (docs/self_training.md,
        # "What keeps self-training from undoing the student")
        DISABLE_AUG_LIST: ['random_object_scaling', 'random_object_rotation']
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
              WORLD_SCALE_RANGE: [0.97, 1.03]
