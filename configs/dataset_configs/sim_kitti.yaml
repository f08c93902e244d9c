# The simulator's KITTI-layout output (the default, CPU-sized setting): a 51.2 m x 51.2 m range
# in front of the car and 0.32 m pillars, a 160 x 160 BEV grid. Everything else as real KITTI.
# The range holds nearly all moderate val cars of the kitti_like preset (beyond 51 m few cars
# keep KITTI's 25 px moderate height); against 64 m x 64 m it costs 36 % fewer cells a step at
# equal accuracy for the same frames seen (docs/training.md, "Sizing the main job's detector").
_BASE_CONFIG_: kitti_dataset.yaml

DATA_PATH: data/sim/kitti_like/default/source  # st3d_plugin.sim.presets: CACHE/NAME/SIZE/DOMAIN

POINT_CLOUD_RANGE: [0, -25.6, -3, 51.2, 25.6, 1]

DATA_PROCESSOR:
    - NAME: mask_points_and_boxes_outside_range
      REMOVE_OUTSIDE_BOXES: True

    - NAME: shuffle_points
      SHUFFLE_ENABLED: {
        train: True,
        test: False
      }

    - NAME: transform_points_to_voxels
      VOXEL_SIZE: [0.32, 0.32, 4]
      MAX_POINTS_PER_VOXEL: 32
      MAX_NUMBER_OF_VOXELS: {
        train: 16000,
        test: 40000
      }
