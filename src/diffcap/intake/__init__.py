"""Real-sensor intake: a user's IMUs and camera -> a calibrated
:class:`~diffcap.data.recording.Recording`.

``imu_csv`` parses raw IMU lines (``docs/imu-input.md``), ``calibration`` turns sensor readings
into bone orientations and free accelerations in the project world (``docs/calibration.md``),
``detect`` runs MediaPipe Pose on video, ``imu_import`` reads already calibrated streams, and
``rig`` ties a calibration take, raw IMU files and keypoints into a Recording.
"""
