NAME: kitti_hdl64e
DESCRIPTION: Velodyne HDL-64E as mounted on the KITTI car (paper, Table 2)
BEAMS: 64
VFOV_DEG: [-23.6, 3.2]
POINTS_PER_BEAM: 1863
SIMULATION:  # ray-cast model for st3d-ld simulate (st3d_plugin/sim/lidar.py)
  MOUNT_HEIGHT_M: 1.73
  AZIMUTH_STEPS: 2083          # 0.173 deg at 10 Hz
  # HDL-64E: two blocks of 32 lasers, lowest first. Elevations and the linear vertical origin
  # offsets are least-squares fits of z/d = tan(theta_k) + h_k/d per ring on the real KITTI
  # sweeps in ../shared/realdata (residual about 0.003 degrees; docs/simulator.md).
  ELEVATION_BLOCKS:
    - LASERS: 32
      ELEVATION_DEG: [-25.0, -24.5, -23.97, -23.33, -22.86, -22.44, -21.93, -21.32, -20.79, -20.22, -19.74, -19.32, -18.8, -18.32, -17.73, -17.19, -16.55, -16.18, -15.66, -15.19, -14.6, -14.05, -13.49, -13.04, -12.56, -12.12, -11.6, -10.96, -10.47, -10.06, -9.57, -9.03]
      VERTICAL_OFFSET_M: [0.116, 0.126]
    - LASERS: 32
      ELEVATION_DEG: [-8.71, -8.31, -8.06, -7.68, -7.29, -7.0, -6.68, -6.33, -5.96, -5.61, -5.25, -4.91, -4.59, -4.22, -3.94, -3.54, -3.24, -2.87, -2.55, -2.21, -1.83, -1.49, -1.2, -0.8, -0.45, -0.09, 0.18, 0.58, 0.87, 1.31, 1.57, 1.94]
      VERTICAL_OFFSET_M: [0.198, 0.209]
  RANGE_NOISE_M: 0.02
  DROPOUT: 0.03
  MIN_RANGE_M: 2.5
  MAX_RANGE_M: 120.0
