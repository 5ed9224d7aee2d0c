# household's six families in a larger, deeper tote (0.28 x 0.38 x 0.12 m), 16 objects with boxes up
# to 12 cm, seen from 0.78 m: a probe of a tote and boxes that the U-net's training scenes do not have.
# Units: metres, kilograms, seconds.
random_seed: 3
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
    translation: [0.31, 0.0, 0.0]   # household: 0.30; 1 cm out, to clear the drop bin's corner
  inner_size: [0.28, 0.38]     # household: 0.22 x 0.30 x 0.10
  wall_height: 0.12

drop_bin:                         # sized for the 14 objects' loose pile (8.4 L)
  pose:
    translation: [0.0, 0.32, 0.0]
  inner_size: [0.30, 0.28]
  wall_height: 0.10

clutter:                          # household's mix, 16 objects
  count: 16
  drop_height: 0.01                # lowest layer's release height above the floor
  settle_time: 2.5
  families:
  - family: cylinder               # cans and tubes
    share: 3
    radius_range: [0.020, 0.035]
    length_range: [0.040, 0.110]
    mass_range: [0.030, 0.150]
  - family: box                    # cartons and blocks (each side drawn from size_range)
    share: 3
    size_range: [0.045, 0.120]
    density_range: [150.0, 600.0]  # kg/m³: packaging, not solid wood
  - family: sphere                 # balls and fruit
    share: 1
    radius_range: [0.022, 0.040]
    mass_range: [0.020, 0.120]
  - family: ellipsoid
    share: 1
    radius_range: [0.020, 0.042]
    mass_range: [0.020, 0.120]
  - family: capsule
    share: 1
    radius_range: [0.015, 0.028]
    length_range: [0.030, 0.070]
    mass_range: [0.020, 0.100]
  - family: procedural             # bottles, jars, bevelled boxes, random convex hulls
    share: 5
    size_range: [0.050, 0.100]
    density_range: [150.0, 500.0]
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
      translation: [0.31, 0.0, 0.78]  # household: [0.30, 0.0, 0.65]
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
  lift_direction: up              # straight up out of the clutter (or axis: back along the cup)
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
