# Parameters of occupancy_node (ros2 run occmae_ros occupancy_node --ros-args --params-file THIS_FILE)
occupancy_node:
  ros__parameters:
    # checkpoint: ""            # default: the bundled realtime checkpoint trained on simulator bags
    device: auto                # auto, cpu or cuda
    # threshold: 0.3            # probability published as occupied; default: the checkpoint's online threshold
    # carve_beyond: 50.0        # metres: beyond it, voxels the cloud's own rays crossed are never published
    #                           # (.inf: none); default: the checkpoint's (the bundled one: 50)
    keep_input: true            # publish the input's own voxels as occupied (probability 1)
    intensity_field: intensity  # e.g. reflectivity for Ouster
    intensity_scale: 0.0        # 0 = auto (1 for 0..1 drivers, 1/255 for 8-bit drivers)
    min_range: 0.0
    max_range: 200.0
    bev_z_min: -1.5             # height band of ~/occupancy_grid, sensor frame, metres
    bev_z_max: 1.0
    publish_occupancy: true
    publish_grid: true
    publish_features: true
    publish_bev_features: false
    publish_markers: false
    max_markers: 20000
    input_qos: best_available   # best_available, sensor_data, reliable, system_default
    num_threads: 2
    encoder: auto               # auto (bfloat16 gather-GEMM where the CPU has it, else float32; spconv on CUDA), spconv, float32, bfloat16
