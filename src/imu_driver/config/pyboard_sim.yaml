# imu_driver pyboard_sim: its parameters, ROS 2 parameters-file form.
# Every parameter with its default, as the node declares it (python -m marcha_bringup.param_files
# writes this file from the declarations; the marcha_bringup tests check it matches them).
# A name the node does not declare is refused at start-up.
/**:
  ros__parameters:
    # python-can interface. One of: canalystii, cantact, etas, gs_usb, iscan, ixxat, kvaser,
    #   neousys, neovi, nican, nixnet, pcan, robotell, seeedstudio, serial, slcan, socketcan,
    #   socketcand, systec, udp_multicast, usb2can, vector, virtual. Read-only (restart to
    #   change).
    interface: virtual
    # python-can channel. Read-only (restart to change).
    channel: marcha
    # Segments worn; the first one's board is the SYNC master. Read-only (restart to change).
    segments: [pelvis, thigh_r, shank_r, foot_r]
    # Board id per segment, same order. Read-only (restart to change).
    board_ids: [1, 2, 3, 4]
    # Sampling rate, Hz. Range [10, 1000]. Read-only (restart to change).
    rate_hz: 100.0
    # Seed of the simulated subject and its sensors. Range [0, 4294967295]. Read-only (restart
    #   to change).
    subject_seed: 1
    # Walking time after the calibration protocol, s. Range [0, 3600]. Read-only (restart to
    #   change).
    walk_s: 30.0
    # Write the true joint angles here (empty: no file). Read-only (restart to change).
    ground_truth_csv: ''
    # Simulated seconds per wall-clock second; other than 1 the boards sample off their
    #   announced rate, which a bridge reports (for exercising the bus only). Range [0.05, 20].
    #   Read-only (restart to change).
    real_time_factor: 1.0
    # Accelerometer full scale, g. One of: 2, 4, 8, 16. Read-only (restart to change).
    accel_range_g: 8
    # Gyro full scale, deg/s. One of: 250, 500, 1000, 2000. Read-only (restart to change).
    gyro_range_dps: 1000
    # Host-side receive jitter added per sample burst, ms. Range [0, 50]. Read-only (restart to
    #   change).
    jitter_ms: 0.0
    # Probability a data frame is lost. Range [0, 1]. Read-only (restart to change).
    frame_loss: 0.0
    # Probability a data frame is sent twice. Range [0, 1]. Read-only (restart to change).
    duplicate_prob: 0.0
    # Probability a corrupt frame follows a data frame. Range [0, 1]. Read-only (restart to
    #   change).
    corrupt_prob: 0.0
    # Start the session again when it ends. Read-only (restart to change).
    loop: false
    # Main board crystal error, ppm (its SYNC timer runs slow by this). Range [-1000, 1000].
    #   Read-only (restart to change).
    clock_ppm: 0.0
    # Boards sample on the main board's SYNC (firmware default); false = free-running, each
    #   board on its own timer and crystal (board_clock_ppm). Read-only (restart to change).
    sync: true
    # Gait realism of the simulated subject: 'off', 'typical', or a comma list of soft_tissue,
    #   impacts, fast_swing, knee_coupling, curved_walking. Read-only (restart to change).
    realism: 'off'
    # Free-running mode: each board's crystal error, ppm, in the order of 'segments' (one value:
    #   every board). Read-only (restart to change).
    board_clock_ppm: [0.0]
