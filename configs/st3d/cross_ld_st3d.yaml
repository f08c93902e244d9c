# LiDAR Distillation, then ST3D across sensors: the last student (Waymo-like 64 -> 32 -> 16*)
# starts the self-training of cross_st3d.yaml; its source batches are the scans of LD's last
# stage, as in ld_st3d.yaml.
_BASE_CONFIG_: cross_st3d.yaml
PRETRAIN_METHOD: lidar_distill
SELF_TRAIN:
    SRC:
        PSEUDO_BEAMS: {SOURCE_PROFILE: waymo_top, MODE: '16*', BEAM_LABELS: ring}
