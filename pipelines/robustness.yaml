# The robustness benchmark (issue 23): quick-sized learners (the CNN-DQN with DQfD
# demonstrations, and the supervised network) trained on nominal conditions, then evaluated,
# frozen, on held-out surgical conditions at three severities each, beside the calibrated visual
# servo, random and the oracle, on the same scenes. Training under randomised conditions is not
# here yet: an evaluate stage scores only learners trained on its own simulate and render stages.
# Every choice is made on val (`-S stages.evaluate.split=val`); the test is opened once per
# published result (docs/results/robustness/run.json).
name: robustness
description: "Held-out surgical conditions at three severities: the nominal-trained DQN and supervised net beside the calibrated visual servo on the same scenes."
seed: 11
threads: 2
stages:
  simulate:
    kind: simulate
    episodes: 160
    steps_per_episode: 60
    splits: {train: 0.7, val: 0.15, test: 0.15}
    eye: {radius_mm: 12.0, motion_mm: 0.05}
    instrument:
      shaft_diameter_mm: 0.6
      marker_diameter_mm: 1.2
      wander_speed_mm_s: [0.4, 1.0]
      quick_move_rate_hz: 0.1
    microscope: {working_distance_mm: 40.0, field_of_view_deg: 14.0, action_step_mm: 0.3, stay_action: false}
    behaviour: {policy: oracle, random_fraction: 0.2}
  render:
    kind: render
    inputs: [simulate]
    resolution: 64
  dqn:
    kind: train
    inputs: [simulate, render]
    agent: dqn
    episodes: 160
    network: {channels: [16, 32, 64], dense: [128, 64], dropout: 0.1}
    gamma: 0.5
    learning_rate: 5.0e-4
    learning_rate_final_fraction: 0.1
    batch_size: 64
    buffer_size: 20000
    learning_starts: 1000
    train_every: 2
    target_update_every: 100
    max_grad_norm: 10.0
    loss: huber
    exploration: {initial: 1.0, final: 0.05, fraction: 0.3}
    lost_marker_penalty_mm: 10.0
    demonstrations: {share: 0.25, margin_mm: 0.1, weight: 1.0, pretrain_steps: 500}
    eval_every: 40
    eval_frames: 512
    checkpoint_every: 40
  supervised:
    kind: train
    inputs: [simulate, render]
    agent: supervised
    episodes: 30
    early_stopping_patience: 4
    network: {channels: [16, 32, 64], dense: [128, 64], dropout: 0.1}
    learning_rate: 5.0e-4
    batch_size: 64
  # Every policy on the same 12 held-out scenes and 24 held-out episodes, nominal and under
  # each level. Ranges: see each condition's comment.
  evaluate:
    kind: evaluate
    inputs: [simulate, render, dqn, supervised]
    episodes: 12
    steps_per_episode: 60
    tolerance_mm: 0.5
    bootstrap_resamples: 1000
    policies:
      dqn: {kind: dqn, model: dqn}
      supervised: {kind: supervised, model: supervised}
      servo: {kind: visual_servo}
      random: {kind: random}
      oracle: {kind: oracle}
    conditions:
      # A dim endo-illuminator far from the marker (light pipes are dimmed against phototoxicity;
      # nominal intensity 0.8-1.2, ambient 0.15-0.35).
      low_light:
        - {render.lighting.intensity: [0.45, 0.6], render.lighting.ambient: [0.08, 0.15]}
        - {render.lighting.intensity: [0.25, 0.35], render.lighting.ambient: [0.04, 0.08]}
        - {render.lighting.intensity: [0.12, 0.2], render.lighting.ambient: [0.02, 0.04]}
      # Sensor noise at high gain (nominal sigma 1-4 grey levels; a camera pushed to +18-24 dB
      # gain in dim light reaches 10-20).
      sensor_noise:
        - {render.optics.noise_sigma: [6.0, 8.0]}
        - {render.optics.noise_sigma: [10.0, 12.0]}
        - {render.optics.noise_sigma: [16.0, 20.0]}
      # The focal plane off the working plane (nominal 0-1.5 mm above the retina): a surgeon's
      # focus left at the vitreous base or on an instrument 2-6 mm above.
      defocus:
        - {render.optics.focus_height_mm: [2.0, 3.0]}
        - {render.optics.focus_height_mm: [3.5, 4.5]}
        - {render.optics.focus_height_mm: [5.0, 6.0]}
      # Eye saccades under local anaesthesia: sudden 0.2-1 mm jumps of the retina.
      eye_saccades:
        - {simulate.eye.saccade_rate_hz: 0.2, simulate.eye.saccade_amplitude_mm: [0.2, 0.5]}
        - {simulate.eye.saccade_rate_hz: 0.5, simulate.eye.saccade_amplitude_mm: [0.3, 0.8]}
        - {simulate.eye.saccade_rate_hz: 1.0, simulate.eye.saccade_amplitude_mm: [0.5, 1.0]}
      # Episodes that start with the marker near the field stop (a fraction of its radius).
      start_near_stop:
        - {simulate.instrument.start_offset_fraction: [0.5, 0.7]}
        - {simulate.instrument.start_offset_fraction: [0.7, 0.85]}
        - {simulate.instrument.start_offset_fraction: [0.85, 0.95]}
      # Extra control latency: the commanded move takes effect 1-3 control steps (100-300 ms)
      # later (camera exposure, processing and actuation).
      latency:
        - {simulate.microscope.latency_steps: 1}
        - {simulate.microscope.latency_steps: 2}
        - {simulate.microscope.latency_steps: 3}
      # Faster instrument motion (nominal 0.4-1 mm/s wander; 2-4 mm/s during peeling and
      # repositioning).
      fast_instrument:
        - {simulate.instrument.wander_speed_mm_s: [1.5, 2.0]}
        - {simulate.instrument.wander_speed_mm_s: [2.0, 3.0]}
        - {simulate.instrument.wander_speed_mm_s: [3.0, 4.0]}
      # Specular reflexes of the light pipe on the retina and the marker (saturating, as on a
      # wet internal limiting membrane).
      glare:
        - {render.conditions.glare: {count: [1, 2], strength: [0.4, 0.6], marker_strength: [0.2, 0.4]}}
        - {render.conditions.glare: {count: [2, 3], strength: [0.7, 0.9], marker_strength: [0.5, 0.7]}}
        - {render.conditions.glare: {count: [3, 5], strength: [0.9, 1.0], marker_strength: [0.8, 1.0]}}
      # A second instrument (light pipe or forceps, 20-25 G) crossing the field, reaching further
      # across it, and over the marker, with severity.
      second_instrument:
        - {render.conditions.second_instrument: {reach_fraction: [0.3, 0.6]}}
        - {render.conditions.second_instrument: {reach_fraction: [0.6, 0.9]}}
        - {render.conditions.second_instrument: {reach_fraction: [0.9, 1.1]}}
      # Motion blur over the camera's exposure (5-30 ms).
      motion_blur:
        - {render.conditions.motion_blur: {exposure_s: [0.005, 0.01]}}
        - {render.conditions.motion_blur: {exposure_s: [0.015, 0.02]}}
        - {render.conditions.motion_blur: {exposure_s: [0.025, 0.03]}}
      # Vitreous haze: contrast lost to a veil (a hazy or haemorrhagic vitreous).
      haze:
        - {render.conditions.haze: {strength: [0.1, 0.2]}}
        - {render.conditions.haze: {strength: [0.3, 0.4]}}
        - {render.conditions.haze: {strength: [0.5, 0.6]}}
      # A blood clot or an air/oil bubble in the vitreous.
      blob:
        - {render.conditions.blob: {opacity: [0.2, 0.3]}}
        - {render.conditions.blob: {opacity: [0.4, 0.5]}}
        - {render.conditions.blob: {opacity: [0.6, 0.8]}}
      # Green-ish reflexes and objects elsewhere in the field (stained membranes, reflections).
      distractors:
        - {render.conditions.distractors: {count: [1, 1]}}
        - {render.conditions.distractors: {count: [2, 3]}}
        - {render.conditions.distractors: {count: [4, 5]}}
  report:
    kind: report
    inputs: [evaluate]
    sample_frames: 8
