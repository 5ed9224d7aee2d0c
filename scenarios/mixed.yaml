# Mixed sizes: thin and fat, short (standing) and long (lying) cylinders. Units: m, kg, s.
random_seed: 7
simulation_duration: 90.0         # at most this long after the clutter settled (s)

plant_config:                     # compliant hydroelastic cylinders, SAP solver
  time_step: 0.004
  contact_model: hydroelastic_with_fallback
  discrete_contact_approximation: sap

robot:
  model: wx250s_suction.sdf       # in station/models/, or a path
  base_pose:
    translation: [0.0, 0.0, 0.0]
  # waist, shoulder, elbow, forearm_roll, wrist_angle, wrist_rotate (rad)
  home_positions: [0.0, -1.85, 1.55, 0.0, 0.8, 0.0]

bin:                              # the tote the objects are picked from
  pose:
    translation: [0.30, 0.0, 0.0]
  inner_size: [0.22, 0.30]
  wall_height: 0.10

drop_bin:                         # sized for the 12 cylinders' loose pile (8.4 L)
  pose:
    translation: [0.0, 0.32, 0.0]
  inner_size: [0.30, 0.28]
  wall_height: 0.10

clutter:
  count: 12
  radius_range: [0.012, 0.045]
  length_range: [0.030, 0.160]
  mass_range: [0.020, 0.150]
  drop_height: 0.01                # lowest layer's release height above the floor
  settle_time: 2.0

camera:
  config:
    name: overhead
    width: 640
    height: 480
    focal: !FovDegrees { y: 45.0 }
    z_near: 0.1
    z_far: 2.0
    depth: true
    label: true
    X_PB:
      translation: [0.30, 0.0, 0.65]
      rotation: !Rpy { deg: [180.0, 0.0, 90.0] }
  depth_noise:
    enabled: true
    stddev_m: 0.0005
    stddev_quadratic: 0.002
    dropout_fraction: 0.01
    edge_dropout: 0.5

suction:                          # a 20 mm bellows cup on a 60 kPa vacuum (about 18.8 N)
  cup_diameter: 0.020
  vacuum_kpa: 60.0
  seal_distance: 0.004
  max_seal_angle_deg: 20.0
  rise_time_s: 0.03
  decay_time_s: 0.03

detector:
  source: unet                    # the shipped RGB-Points U-net; or oracle, heuristic

planner:
  approach: auto                  # vertical (the paper), normal, or auto: vertical unless the face tilts
  pregrasp_standoff_m: 0.06
  lift_height_m: 0.10
  carry_clearance_m: 0.16         # tip height above the tote rim before carrying
  drop_height_m: 0.15

task:                             # stop after this many attempts or this long
  max_attempts: 30
  max_time_s: 90.0
  max_consecutive_failures: 5

replay:
  enabled: true
  path: replay.html
  frames_per_second: 30
