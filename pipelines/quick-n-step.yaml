# The n-step ablation of the quick preset: pipelines/quick.yaml (DQfD with 500 pre-training
# steps, one-step targets) with n-step returns (n_step: each stored transition sums the next n
# shaped rewards and bootstraps with gamma^n). The supervised and tabular stages are the same
# in every variant and made once.
#
# `fovea run pipelines/quick-n-step.yaml` prints the table of the variants and writes
# sweeps/quick-n-step/matrix.csv; each variant's report is in reports/quick-n-step-*/.
# What the variants scored: docs/results/quick-n-step/notes.md.
name: quick-n-step
seed: 7
matrix:
  stages.dqn.n_step: [1, 3, 5]
threads: 2
stages:
  simulate:
    kind: simulate
    episodes: 160             # 112 train episodes: 6,720 labelled frames for the learners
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
  # The paper's CNN-DQN (Algorithm 1) with Table 1's shape at a quarter of its widths, trained
  # online on fresh scenes (never a val or test one). Choices, against Stable-Baselines3's and
  # CleanRL's DQN defaults:
  dqn:
    kind: train
    inputs: [simulate, render]
    agent: dqn
    episodes: 160             # 9,600 environment steps: the budget of `make pipeline`
    episodes_per_round: 2     # two episodes played in parallel per learner round
    network:
      channels: [16, 32, 64]  # Table 1's 32/64/128 halved: ~4x fewer conv FLOPs
      dense: [128, 64]        # Table 1's 256/128 halved
      dropout: 0.1            # Table 2's 0.5 slows a short run; dropout adds noise to Q targets
    gamma: 0.5                # short horizon: greedy distance reduction is near-optimal here,
                              # and a small gamma keeps the TD targets' noise low
    learning_rate: 5.0e-4     # SB3: 1e-4; a small network and a short run take a larger step
    learning_rate_final_fraction: 0.1   # linear decay to 5e-5 so the last weights settle
    batch_size: 64            # Table 2
    buffer_size: 20000        # every transition of the run fits (~250 MB of 64 px frames)
    learning_starts: 1000     # SB3/CleanRL warm up on random play first
    train_every: 2            # SB3: 4; env steps are cheap next to gradient steps
    target_update_every: 100  # gradient steps between hard target copies
    max_grad_norm: 10.0       # SB3's default
    loss: huber               # SB3's default; Eq. 12's MSE is `loss: mse`
    exploration: {initial: 1.0, final: 0.05, fraction: 0.3}   # Eq. 9, SB3-like
    lost_marker_penalty_mm: 10.0
    # DQfD (Hester et al. 2018): the render train split's transitions as demonstrations, a
    # quarter of every mini-batch, a margin loss that makes the oracle's action win by 0.1 mm,
    # and 500 gradient steps on them alone first; what each part did:
    # docs/results/quick/notes.md.
    demonstrations: {share: 0.25, margin_mm: 0.1, weight: 1.0, pretrain_steps: 500}
    eval_every: 20
    eval_frames: 512
    checkpoint_every: 40
  # The paper's simpler variant: tabular Q-learning (Eq. 10) on the marker's binned image
  # offset: 11 bins per axis over +-0.4 of the half-frame (2.3 px = 0.36 mm each); what was
  # tried for the bins, and what it was judged on: docs/results/quick/notes.md.
  tabular:
    kind: train
    inputs: [simulate, render]
    agent: tabular
    episodes: 2000            # ~30 s: a table learns from many cheap episodes (no rendering)
    gamma: 0.5
    tabular: {bins_per_axis: 11, range_fraction: 0.4, learning_rate: 0.1}
  # Not the paper's method: the same network trained with cross-entropy on the oracle's labels
  # of the render stage's train frames (behaviour cloning), kept at its best val epoch: the
  # DQN's network and frames with the answer given, a reference for the DQN.
  supervised:
    kind: train
    inputs: [simulate, render]
    agent: supervised
    episodes: 30              # at most 30 epochs over the 6,720 train frames
    early_stopping_patience: 4
    network:
      channels: [16, 32, 64]
      dense: [128, 64]
      dropout: 0.1
    learning_rate: 5.0e-4
    batch_size: 64
  # Every policy on the same 12 held-out test scenes, closed loop; the agents also label the
  # render stage's test frames (open loop).
  evaluate:
    kind: evaluate
    inputs: [simulate, render, dqn, tabular, supervised]
    episodes: 12
    steps_per_episode: 60
    tolerance_mm: 0.5
    bootstrap_resamples: 1000
    policies:
      dqn: {kind: dqn, model: dqn}
      tabular: {kind: tabular, model: tabular}
      supervised: {kind: supervised, model: supervised}
      servo: {kind: visual_servo}
      random: {kind: random}
      oracle: {kind: oracle}
  # reports/<variant>/: report.md, a self-contained report.html, metrics.json and the figures.
  report:
    kind: report
    inputs: [evaluate]
    sample_frames: 8
