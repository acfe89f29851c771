/**:
  ros__parameters:
    pyramid:
      # Voxel size of the dense level; all [voxels] lengths scale with it. [m] Range [0.0001, 100].
      voxel_size: 0.05
      # Pyramid levels; level l has voxel voxel_size * 2^l, the last one is the sparse level. Range
      # [2, 6].
      num_levels: 3
      # Cap on dense-level points per cloud (random subset beyond it). Range [100, 1e+06].
      max_dense_points: 8000
      # Cap on the points of each level between the dense and the sparse one (random subset beyond
      # it); descriptors are computed there, so this bounds their time and memory on large maps.
      # Range [100, 1e+06].
      max_middle_points: 20000
      # Cap on sparse-level points per cloud (farthest point sampling beyond it, from a random pool
      # of 20 times the cap where the level holds more). Range [16, 20000].
      max_sparse_points: 800
      # Source points closer than this to the source origin are dropped (0 = off). [m] Range [0,
      # inf).
      min_range: 0.0
      # Source points farther than this from the source origin are dropped (0 = off). [m] Range [0,
      # inf).
      max_range: 0.0
    features:
      # Feature extractor: fpfh (sign-invariant FPFH on radius normals) or learned (the Cross-PCR
      # network; needs torch and a checkpoint). One of: fpfh, learned. (read-only)
      backend: 'fpfh'
      # Checkpoint of the learned backend; empty = the one shipped in the package.
      checkpoint: ''
      # Learned backend: where pyramid.voxel_size differs from the voxel the checkpoint was trained
      # at, the network sees both clouds scaled by the ratio of the two (an outdoor map at 0.25 m
      # through a checkpoint of 0.05 m rooms: one fifth; every other stage stays in metres); false
      # = a ConfigError instead.
      scale_to_checkpoint: true
      # Radius of the normal estimation neighbourhood. [voxels] Range [1, 100].
      normal_radius: 6.0
      # Dense points whose normal neighbourhood is a line at least this much (1 - lambda_mid /
      # lambda_max; one ring of a spinning LiDAR on a floor, whose normal PCA cannot tell) take the
      # plane of the matched source point, turned across the line, in the refinement and the
      # re-scoring, where the two normals differ by under 45 deg (0 = off, the default: every point
      # keeps its own normal; 0.8 is the value measured). Range [0, 1].
      line_linearity: 0.0
      # Radius of the descriptor support. [voxels] Range [1, 200].
      feature_radius: 16.0
      # Radius of a second, wider descriptor computed one level coarser and concatenated (0 = off).
      # [voxels] Range [0, 400].
      context_radius: 0.0
      # Pyramid level the descriptors are computed on (coarser levels look alike across sensors of
      # different density); dense and sparse points take the nearest one. Range [0, 5].
      level: 1
      # Neighbour cap for normals and descriptors. Range [8, 5000].
      max_neighbors: 300
      # Torch device for learned backends: auto, cpu, cuda, cuda:N. (read-only)
      device: 'auto'
    sparse:
      # Candidates per source sparse point by feature similarity (1 = one-to-one ablation). Range
      # [1, 32].
      top_k: 3
      # Also keep the target-to-source top-k candidates (symmetric generation).
      mutual: false
      # Consistency threshold sigma_d on pairwise length differences (TRIM). [voxels] Range [0.1,
      # 100].
      sigma: 2.0
      # Pick key correspondences by spectral matching; off = the keys chosen by feature similarity
      # instead (an ablation; the strict selection around them still runs, see
      # sparse.second_order).
      spectral: true
      # Number of key correspondences kept by spectral matching. Range [1, 2000].
      num_keys: 200
      # Spatial non-maximum suppression radius among key correspondences. [voxels] Range [0, 100].
      nms_radius: 2.0
      # Power-iteration steps for the leading eigenvector. Range [1, 200].
      power_iterations: 15
      # Second-order consistency: hadamard (S_s * ((S_k * W_k) S_s)), product (the paper-literal
      # S_s * (S_k W_k S_s)), off. One of: hadamard, product, off.
      second_order: 'hadamard'
      # Refined correspondences kept per key correspondence. Range [1, 500].
      k_filter: 20
      # Cap on candidate sparse correspondences (highest similarity kept); the consistency matrices
      # are its square (the spectral step peaks at 0.25 GB at 4000 and 1.5 GB at 10000, up to twice
      # that given gravity and with candidates over 20 m from the cloud's centre). Range [16,
      # 10000].
      max_candidates: 4000
    dense:
      # Run the dense stage; off = one-stage (sparse only) ablation.
      enabled: true
      # Candidates per source dense point by feature similarity. Range [1, 32].
      top_k: 3
      # Dense correspondences kept per refined sparse correspondence. Range [3, 1000].
      group_size: 40
      # Sparse-to-dense consistency that ranks the group members: sparse (the mode of
      # sparse.second_order), hadamard, product, off. Pinning it lets an ablation switch the sparse
      # strict selection alone. One of: sparse, hadamard, product, off.
      second_order: 'sparse'
      # Cap on candidate dense correspondences (highest similarity kept). Range [100, 1e+06].
      max_candidates: 20000
      # Cap on refined sparse correspondences that seed a group (hypotheses). Range [1, 10000].
      max_groups: 400
      # Columns of the sparse-to-dense consistency matrix processed at once (memory against speed;
      # the groups do not depend on it: their sums are exact, and every block takes the whole set's
      # precision). Range [64, 1e+06].
      chunk_size: 4096
    estimation:
      # Truncation distance tau_0 of the chamfer-like hypothesis score. [voxels] Range [0.1, 100].
      tau: 2.0
      # Best hypotheses refined and re-scored on the dense level (0 = the paper's sparse count
      # alone). Range [0, 100].
      rescore_top: 10
      # Dense source points (an even subset) used while re-scoring; the final refinement and the
      # acceptance checks use all of them. Range [100, 1e+06].
      rescore_points: 2000
      # Score of the re-scored poses: surface (share of source points on a target surface: a target
      # point within surface_radius, point-to-plane distance under surface_distance, normals within
      # surface_angle; minus free_space_weight times the free-space violation) or points (share of
      # source points within acceptance.inlier_distance of a target point). One of: surface,
      # points.
      rescore_metric: 'surface'
      # Search radius for the target surface point of a source point (spans the rings of a sparse
      # LiDAR map). [voxels] Range [0.5, 100].
      surface_radius: 6.0
      # Largest point-to-plane distance that counts as on the surface. [voxels] Range [0.05, 100].
      surface_distance: 1.0
      # Largest angle between the source and target normals that counts as the same surface
      # (sign-free). [deg] Range [1, 90].
      surface_angle: 30.0
      # Weight of the free-space violation subtracted from the surface score (0 = off; the
      # violation needs acceptance.free_space_check, a single-viewpoint source). Range [0, 100].
      free_space_weight: 5.0
      # Weight in the surface score of the source points on its plane_count largest planes (a
      # room's floor and walls fit a symmetric room's wrong poses as well as the truth; what stands
      # off them tells the poses apart). 1 = every point alike. Range [0, 1].
      plane_weight: 0.3
      # Largest planes of the source that plane_weight applies to (each must hold a tenth of its
      # dense points). Range [0, 20].
      plane_count: 3
      # Thickness (half-width) of those planes. [voxels] Range [0.05, 100].
      plane_distance: 0.8
      # Where the source's up is unknown (no gravity given, no restricting prior), the surface
      # score counts a level map's floor as filled over the map's footprint
      # (pointcloud.floor_gaps): a 16-beam map holds a floor in a few arcs 2-6 m from its scan
      # positions, which a camera at the truth sees and a wrong pose with the floor on a wall does
      # not need. The filled points count for the surface score only (the re-scoring and the
      # ambiguity check), not for the refinement, the free-space test or the acceptance fitness; a
      # map not level along gravity.target_down (its up further than 10 deg from its dominant axes)
      # or without a floor band is not filled. Given an up, every pose keeps its floor on the
      # floor, and the filling would only bring the scores of the right pose and its rivals closer.
      fill_floor: true
      # Closing radius of the map's footprint for fill_floor (gaps up to twice it between its
      # points are closed; holes it encloses are filled whatever their size). [voxels] Range [0,
      # 1000].
      fill_close: 12.0
    search:
      # Run the search (needs estimation.rescore_top > 0; skipped under prior.mode restrict, which
      # rules out the far poses it would add).
      enabled: true
      # Turns about up tried, evenly over 360 degrees. Range [4, 720].
      yaw_steps: 72
      # Grid cell. [voxels] Range [1, 100].
      cell: 4.0
      # Distinct best poses of the search that are refined and re-scored. Range [1, 100].
      candidates: 10
      # Poses of the search further apart than this translation (or than
      # acceptance.distinct_rotation) are distinct candidates. [voxels] Range [0, inf).
      distinct_translation: 6.0
      # Cap on the cells of the search grid (the target bounding box plus the source extent); the
      # cell grows beyond it. Each thread of the block pool holds a grid of its own while the turns
      # run side by side (about 24 bytes per cell). Range [10000, 2e+08].
      max_cells: 500000
      # Correlate horizontal surfaces and the two wall directions of the target separately: a
      # source point scores only near target surfaces of its own orientation (ranks the truth
      # higher in the search, but did not raise the registered share on the tuning views; off by
      # default).
      normal_channels: false
      # Without gravity, also search about each dominant axis of the source normals (both signs:
      # the floor, ceiling and wall directions of a room), not only about the up the best
      # hypothesis implies (a wrong hypothesis can imply an up turned by 90 or 180 degrees).
      source_axes: true
      # Without gravity, the target direction the search and turns go about: gravity (the up of
      # gravity.target_down) or auto (that up when it is within 10 degrees of a dominant axis of
      # the target normals, as in a map with its floor level; else the most populated dominant
      # axis: a map built in a tilted camera frame, as 3DMatch fragments are). One of: auto,
      # gravity.
      target_up: 'auto'
      # Turns about up tried per extra axis of source_axes. Range [4, 720].
      axis_yaw_steps: 24
      # Distinct best poses per extra axis of source_axes that are refined and re-scored. Range [1,
      # 100].
      axis_candidates: 3
      # Symmetric alternatives of the best pose: it is also turned about the target up by every
      # multiple of 360 / turns degrees (4: the 90, 180 and 270 degree turns of a right-angled
      # room), and the best translations at each of those turns are refined and re-scored; 1 or
      # less: off. Range [0, 36].
      turns: 4
      # Distinct best translations kept per turn of turns. Range [1, 20].
      turn_candidates: 2
    refinement:
      # Refinement: point_to_plane (onto the target's planes), gicp (Open3D; where a pose must stay
      # upright given gravity, point_to_plane about the vertical refines it instead), none. One of:
      # point_to_plane, gicp, none.
      method: 'point_to_plane'
      # ICP iterations. Range [1, 500].
      max_iterations: 30
      # ICP correspondence gate. [voxels] Range [0.1, 100].
      max_correspondence_distance: 3.0
    acceptance:
      # Distance under which a dense source point counts as an inlier for fitness. [voxels] Range
      # [0.1, 100].
      inlier_distance: 2.0
      # Minimum fraction of dense source points within inlier_distance of the target. Range [0, 1].
      min_fitness: 0.3
      # Minimum number of inlier dense source points. Range [0, inf).
      min_inliers: 30
      # Minimum smallest eigenvalue of mean(n n^T) over inlier normals; below it the view is
      # degenerate (a wall, a floor-wall corner). Range [0, 0.34].
      min_normal_eigenvalue: 0.03
      # Minimum smallest eigenvalue of mean(n n^T) over the target normals where the inliers land:
      # below it they lie on surfaces that leave a direction free (a small cloud on one wall of the
      # map slides along it), and the answer is degenerate. Right answers on tuning views went down
      # to 0.0038, so this rejects only near-free slides. Range [0, 0.34].
      min_map_normal_eigenvalue: 0.002
      # Reject when a distinct hypothesis scores at least this fraction of the best (1 = never
      # reject as ambiguous). Range [0.01, 1].
      max_ambiguity: 0.75
      # max_ambiguity when a gravity_source is given: the rivals are then only turns about the
      # vertical and translations, and a close second is less often the truth in disguise. Range
      # [0.01, 1].
      max_ambiguity_gravity: 0.8
      # Without gravity, when a pose only the correlative search found must have a chain pose at
      # the same place to be accepted (else it is rejected as unconfirmed): always; or only where
      # the target is not level along gravity.target_down (tilted), so that the search turned about
      # an axis guessed from the map. In a level map the search tries the source up of the best
      # hypothesis and of each dominant source axis, and its answer must beat all of them as any
      # answer must (max_ambiguity). One of: always, tilted.
      confirm_search: 'tilted'
      # The source is one scan from its frame origin (a depth frame, one LiDAR sweep): reject poses
      # that put target points on observed rays in front of observed surfaces.
      free_space_check: true
      # Largest accepted fraction of such target points. Range [0, 1].
      max_free_space_violation: 0.05
      # Largest free-space violation of a rival that the ambiguity check still counts as credible:
      # looser than max_free_space_violation, as a rival refined on the re-scoring subset and held
      # to a gravity a degree off can violate more than it would at its best. Range [0, 1].
      rival_free_space_violation: 0.1
      # Depth tolerance in front of an observed surface for the free-space check. [voxels] Range
      # [0, 100].
      free_space_margin: 3.0
      # Hypotheses further apart than this rotation are distinct. [deg] Range [0.01, 180].
      distinct_rotation: 10.0
      # Hypotheses further apart than this translation are distinct. [voxels] Range [0.01, inf).
      distinct_translation: 6.0
    prior:
      # seed: add the guess (refined) as a hypothesis; restrict: also keep only candidates
      # consistent with the guess and reject answers far from it; track: as restrict, but first
      # refine the guess alone (no descriptors, no matching) and return that answer when it passes
      # every acceptance check (no ambiguity check: it has no rivals), else run the chain as
      # restrict (a robot tracking its pose frame to frame). The node defaults to track (the
      # library to seed). One of: seed, restrict, track.
      mode: 'track'
      # restrict and track: accepted deviation of the answer from the guess. [m] Range [0, inf).
      translation_radius: 1.0
      # restrict and track: accepted rotation of the answer away from the guess. [deg] Range [0,
      # 180].
      rotation_radius: 30.0
    gravity:
      # Direction of gravity in the target frame (REP 103 maps: -z). One of: -z, +z, -y, +y, -x,
      # +x.
      target_down: '-z'
      # Largest accepted angle between the gravity given, mapped by the answer, and the target's
      # (the IMU's error plus the refinement's freedom); it also bounds how far the answer refined
      # without gravity turns from the gravity given (info free_tilt_deg): beyond it, where that
      # answer fits better than the one held upright (a tie is no evidence), the answer is rejected
      # as gravity. [deg] Range [0.1, 90].
      tolerance: 5.0
      # With a source_height (a camera at a known height on a ground robot): largest accepted
      # difference between it and the answer's height of the source origin along the target's up;
      # poses further off are ruled out and the refinement keeps the height given. [m] Range [0,
      # inf).
      height_tolerance: 0.1
      # A global registration given gravity that passes every check is run again with the gravity
      # negated; when that answer passes them too and fits the clouds better, the first is rejected
      # as gravity (the gravity given may point up: an accelerometer reads up at rest). Costs a
      # second registration per accepted global answer; a guess or a tracked answer skips it.
      check_sign: false
    # Seed of every random choice (the subsets of the point caps, drawn when a cloud is prepared: a
    # cloud prepared with another seed is refused). At most 2^63 - 1, what a ROS integer parameter
    # and a YAML file hold. Range [0, 9.22337e+18].
    seed: 0
    ros:
      # localize: register camera clouds against a map (robot localisation); calibrate: the map
      # topic carries the LiDAR scans of a camera-LiDAR rig, and every cloud recorded through
      # ~/record is added to the extrinsic the node fits and publishes on /tf_static (see the
      # README, Extrinsic calibration). One of: localize, calibrate. (read-only)
      mode: 'localize'
      # Map cloud file (.pcd, .ply, .npy, map frame) loaded at start; empty = take the map from the
      # map topic instead. (read-only)
      map_file: ''
      # Frame of the map: header.frame_id of every output; a map message in another frame is
      # refused. Empty = use the map message's frame. (read-only)
      map_frame: 'map'
      # Direction of gravity (down) in the camera frame as "x,y,z", for a camera fixed on a ground
      # robot (e.g. "0,1,0" for a level optical frame); registration then turns only about the
      # vertical (see the gravity.* keys). It points down: an accelerometer at rest reads up; a
      # vector pointing up is not caught and can give accepted upside-down answers. Empty =
      # unknown.
      gravity_in_camera: ''
      # Height of the camera's origin in the map frame along the map's up [m] (its mount height on
      # a ground robot plus the floor's height in the map, e.g. "1.2"); needs
      # ros.gravity_in_camera. Registration then keeps it (see gravity.height_tolerance). Empty =
      # unknown.
      camera_height: ''
      # The camera's mount on the robot, T_base_camera (the camera frame's pose in the base frame)
      # as "x,y,z,qx,qy,qz,qw" (m, unit quaternion): each accepted result is also published on
      # ~/base_pose as the base's pose in the map, T_map_base = T_map_camera T_base_camera^-1, with
      # its covariance carried over (a pose filter such as robot_localization reads a pose as the
      # base's). Empty = ~/base_pose is not published.
      camera_in_base: ''
      # Required frame of input clouds (child frame of ~/transform). Empty = accept any frame and
      # use each cloud's header.frame_id.
      camera_frame: ''
      # Durability of the map subscription; volatile is needed for map publishers that are volatile
      # (e.g. pcl_ros pcd_to_pointcloud). One of: transient_local, volatile. (read-only)
      map_durability: 'transient_local'
      # Reliability of the map subscription (best_effort also matches best-effort publishers, and
      # needs map_durability volatile: DDS keeps no map for a best-effort reader that comes later).
      # One of: reliable, best_effort. (read-only)
      map_reliability: 'reliable'
      # Reliability of the cloud subscription; best_effort matches every publisher, reliable only
      # reliable ones. One of: best_effort, reliable. (read-only)
      cloud_reliability: 'best_effort'
      # Clouds buffered for the worker; when full the oldest is dropped (and counted). Range [1,
      # 1000]. (read-only)
      cloud_queue_size: 1
      # Refuse clouds whose stamp is older than this on the node clock (sim time aware), or further
      # ahead of it (a sender whose clock is off); 0 = off. Not checked while a sim-time clock has
      # not started (no /clock yet). [s] Range [0, 3600].
      max_frame_age: 0.0
      # Refuse clouds with fewer finite points. Range [1, 1e+08].
      min_points: 100
      # Pass the last accepted transform to the registrar as init_T_target_source (false: every
      # frame registers globally, but an ~/initial_guess still counts until a registration is
      # accepted).
      use_previous_as_prior: true
      # localize, prior.mode track: a frame whose prior is an ~/initial_guess that no accepted
      # registration has confirmed yet goes through the chain (as prior.mode restrict, with its
      # ambiguity check) instead of being tracked from it; the node tracks from its own accepted
      # poses. A user's guess is rough (from a guess 10 deg and 0.5 m off, tracking accepted 3
      # answers more than the chain on 60 test views, all three wrong; the chain called them
      # ambiguous).
      confirm_initial_guess: true
      # localize: a frame's prior from the node's own accepted poses. none: the last accepted pose;
      # constant_velocity: the motion between the last two accepted poses continued to the frame's
      # stamp (as a tracking odometry assumes), so a turning or driving camera starts nearer its
      # pose. Falls back to the last pose when those two are more than ros.motion_max_gap apart or
      # the frame is further after them, after a rejection, and when the step predicted exceeds
      # prior.translation_radius or prior.rotation_radius. One of: constant_velocity, none.
      motion_model: 'constant_velocity'
      # constant_velocity: longest time between the two accepted poses, and from the later one to
      # the frame, over which the motion is continued. [s] Range [0, 3600].
      motion_max_gap: 1.0
      # localize: with a prior (the last accepted pose or ~/initial_guess), register against the
      # map points within this radius of where the prior puts the middle of the frame (its median
      # point) instead of the whole map, which is thinned to pyramid.max_dense_points: a
      # building-scale map keeps its detail where the camera looks. The frame's extent about its
      # middle plus the prior's uncertainty, and a third more (e.g. 5 for a depth camera seeing 6
      # m). The crop is prepared again once its centre has moved a quarter of the radius; without a
      # prior, or where the crop holds too few points, the whole map is used. 0 = always the whole
      # map. [m] Range [0, 100000].
      map_crop_radius: 0.0
      # Forget the prior after this many consecutive rejections (global relocalisation); 0 = never.
      # Range [0, 1e+06].
      reset_prior_after_rejects: 3
      # Also publish ~/transform for rejected results (the status says they were rejected); ~/pose
      # is never published for them.
      publish_rejected_transform: false
      # Broadcast accepted results on /tf as ros.map_frame -> ros.tf_child_frame
      # (tf2_msgs/TFMessage, stamped with the cloud) in ros.mode localize; calibrating, only the
      # extrinsic is published, on /tf_static. Rejected results never reach /tf.
      publish_tf: true
      # Child frame of the /tf broadcast. Empty = the camera frame followed by "_registered", which
      # never becomes a second parent of a camera frame that the robot's own tree (URDF, drivers)
      # already places; name the camera frame itself when nothing else publishes it.
      tf_child_frame: ''
      # Publish ~/aligned_cloud (the input cloud in the map frame) while it has subscribers.
      publish_aligned_cloud: true
      # Publish ~/correspondences and ~/correspondence_markers while they have subscribers.
      publish_correspondences: true
      # Cap on correspondence lines in ~/correspondence_markers. Range [1, 1e+06].
      max_marker_lines: 2000
      # Lower bound of the residual standard deviation used in the pose covariance. [m] Range
      # [1e-06, 10].
      covariance_noise_floor: 0.01
      # Multiplier of the pose covariance (correspondences are not independent; > 1 is more
      # honest). Range [1e-06, 1e+06].
      covariance_scale: 1.0
      # Rejections with the same reason are logged at most once per this period. [s] Range [0,
      # 3600].
      log_throttle: 5.0
      # Threads of the registration core's block pool (see CROSS_PCR_THREADS); 1 leaves the other
      # cores to the executor taking in clouds (an early release measured 2.4 frames/s with 1 and
      # 1.3 with 2 on 2 cores at 30 Hz; later runs showed no difference, docs/node_throughput.md);
      # 0 = the core's default (CROSS_PCR_THREADS, else the CPUs, at most 8). Range [0, 256].
      threads: 1
      # calibrate: the extrinsic as designed, T_map_camera as "x,y,z,qx,qy,qz,qw" (m, unit
      # quaternion); registrations stay near it (prior.mode restrict, 0.25 m, 10 deg) and the joint
      # fit starts from it until 3 are accepted. Empty = none (~/initial_guess also sets it).
      calibration_guess: ''
      # calibrate: YAML file rewritten with the extrinsic after every recording (quaternion, rpy,
      # matrix, URDF joint); empty = none.
      calibration_file: ''
      # calibrate: a cloud is registered only against a scan stamped within this of it (the two
      # taken together); 0 = any scan. [s] Range [0, 3600].
      calibration_stamp_tolerance: 0.1
      # calibrate: recordings kept (the oldest is dropped beyond); the joint fit runs over all of
      # them after each recording (about 0.1 s per recording on 2 cores). Range [1, 1000].
      # (read-only)
      calibration_max_recordings: 30
      # calibrate: also the jackknife sigma over recordings after each recording (/diagnostics
      # calibration_jackknife_deg / _m; the sigma to trust, see the README), one more fit per
      # recording: its cost grows with the square of the recordings. (read-only)
      calibration_jackknife: false
      # Period of the /diagnostics heartbeat: the last status again with the counters of the moment
      # and seconds_since_status, whether clouds arrive or not. [s] Range [0.05, 3600]. (read-only)
      status_period: 1.0
      # A heartbeat this long after the last status (no cloud handled: the camera stopped, or the
      # worker is busy on one job) says so at WARN level at least, with stale: true (0 = off: it
      # repeats the last level). [s] Range [0, 86400].
      stale_after: 10.0
