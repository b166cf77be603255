# Published reference calibration for images/img_00..img_03.jpg (same camera, same photos).
# Verbatim values from opencv_contrib modules/aruco/samples/tutorial_camera_charuco.yml
# (copy of the original file kept in extras/tutorial_camera_charuco.yml.orig).
image_size: [640, 480]        # width, height -- same resolution as images/ (no rescaling)
fx: 452.51072219637672
fy: 456.76707935146891
cx: 317.70297317353277
cy: 277.75155919135995
distortion: [0.12136925618707872, -1.0854664722560681, 0.00011786843796668460, -0.00046240686046485508, 2.9542589406810080]  # k1 k2 p1 p2 k3
flags: 0                      # as stored in the file (no fixed parameters, 5-coefficient model)
avg_reprojection_error: 0.18234905535936044
calibration_time: "Wed 08 Dec 2021 05:13:09 PM MSK"
info_in_file: "The camera calibration parameters were obtained by img_00.jpg-img_03.jpg from aruco/tutorials/aruco_calibration/images"
method: >-
  opencv_contrib modules/aruco/samples/calibrate_camera_charuco.cpp (same commit), run as
  -w=5 -h=7 -sl=0.04 -ml=0.02 -d=10 -v=img_%02d.jpg: detectMarkers -> calibrateCameraAruco ->
  interpolateCornersCharuco(with that K, dist) -> calibrateCameraCharuco(flags=0).
source:
  repo: https://github.com/opencv/opencv_contrib
  path: modules/aruco/samples/tutorial_camera_charuco.yml
  added_in_commit: a965b9bbf201a49ff1a5d2523cc9702473351238   # 2021-12-18, A. Panov, "...add calibration photos..."
  tag_checked: 4.6.0 (db16caf6ceee76b43b94c846be276e92a43e9700); unchanged through b042744ae4515c0a7dfa53bda2d3a22f2ec87a68
  blob: f1ded5993ad6b1d1db632b530f8f8bddb227f7da
  also_at: opencv/opencv samples/data/aruco/tutorial_camera_charuco.yml (identical content)
  statement: opencv_contrib aruco_calibration.markdown @4.6.0 line 74 - "The camera calibration parameters from samples/tutorial_camera_charuco.yml were obtained by aruco_calibration/images/img_00.jpg-img_03.jpg."
licence: Apache-2.0
