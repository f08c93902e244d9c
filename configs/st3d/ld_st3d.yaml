# LiDAR Distillation, then ST3D: the last 16* student starts the self-training of st3d.yaml.
# Its source batches are the scans of LD's last stage (the source frames thinned to 16*, with
# their labels): what the student last trained on, not the 64-beam scans it never saw.
_BASE_CONFIG_: st3d.yaml
PRETRAIN_METHOD: lidar_distill
SELF_TRAIN:
    SRC:
        PSEUDO_BEAMS: {SOURCE_PROFILE: kitti_hdl64e, MODE: '16*', BEAM_LABELS: ring}
