# The small default pipeline: `make pipeline` runs it on a fresh clone in about a minute after
# the build. 40 episodes of up to 60 control steps (6 s of surgery each at 10 Hz), 64x64 frames.
name: quick
seed: 7
threads: 2
stages:
  simulate:
    kind: simulate
    episodes: 40
    steps_per_episode: 60
    splits: {train: 0.7, val: 0.15, test: 0.15}
    control_hz: 10.0          # microscope control loop and frame rate, Hz
    physics_substeps: 8       # 80 Hz physics: tremor (8-12 Hz) is resolved
    eye:
      radius_mm: 12.0
      motion_mm: 0.05         # slow patient eye drift, RMS mm
    instrument:
      shaft_diameter_mm: 0.6  # 23 G
      marker_diameter_mm: 1.2
      wander_speed_mm_s: [0.4, 1.0]
      tremor_hz: [8.0, 12.0]
      tremor_amplitude_mm: [0.01, 0.04]
      quick_move_rate_hz: 0.1
    microscope:
      working_distance_mm: 40.0
      field_of_view_deg: 14.0 # about 9.8 mm of retina across the frame
      action_step_mm: 0.3
      stay_action: false      # the paper's four actions
    behaviour:
      policy: oracle
      random_fraction: 0.2
  render:
    kind: render
    inputs: [simulate]
    resolution: 64
    lighting:
      ambient: [0.15, 0.35]
      colour_temperature_k: [3500.0, 6500.0]
    optics:
      noise_sigma: [1.0, 4.0]
      defocus_px_per_mm: 0.6
