# The paper's configuration (Rajan & Vennila 2024, section 3.4, Tables 1 and 2): 128x128x3
# frames, the Table 1 CNN (8,515,524 parameters with the four actions), 1000 training episodes
# ("epochs"), batch 64, dropout 0.5, ReLU.
#
# Choices the paper leaves open, made so that the whole file runs in about 90 minutes on 2
# cores: 50-step episodes (5 s of surgery at 10 Hz) and a gradient step every 6 environment
# steps (1000 episodes -> at most 50,000 steps and ~8,200 gradient steps of batch 64; Table 2
# gives neither). The lost-marker penalty is `auto`: at gamma 0.9 the default microscope's
# field stop (4.67 mm on the retina) needs at least 4.67 (1 - 0.9^50) / 0.1 = 46.4 mm, or
# losing the marker near the edge would beat re-centring it. Measured run times:
# docs/results/paper/notes.md. pipelines/quick.yaml is the small default.
name: paper
description: "The paper's configuration and recipe (Tables 1 and 2, Algorithm 1): the plain epsilon-greedy DQN."
seed: 2024
threads: 2
stages:
  simulate:
    kind: simulate
    episodes: 200
    steps_per_episode: 50     # 5 s of surgery per episode at 10 Hz
    splits: {train: 0.7, val: 0.15, test: 0.15}
    behaviour: {policy: oracle, random_fraction: 0.2}
  render:
    kind: render
    inputs: [simulate]
    resolution: 128           # the paper's input
  train:
    kind: train
    inputs: [simulate, render]
    agent: dqn
    episodes: 1000            # Table 2: 1000 epochs
    episodes_per_round: 2
    network:
      channels: [32, 64, 128] # Table 1
      dense: [256, 128]
      dropout: 0.5            # Table 2
    batch_size: 64            # Table 2
    gamma: 0.9
    learning_rate: 0.0001
    buffer_size: 50000        # ~2.5 GB of 128x128 frames
    learning_starts: 1000
    train_every: 6            # ~5 replays per transition (SB3: 8 at batch 32, train_freq 4)
    target_update_every: 500
    loss: huber
    lost_marker_penalty_mm: auto
    exploration: {initial: 1.0, final: 0.05, fraction: 0.3}
    eval_every: 50
    checkpoint_every: 100     # each checkpoint writes the ~2.4 GB replay buffer
  # The paper's simpler variant, tabular Q-learning (Eq. 10) on the binned marker offset.
  tabular:
    kind: train
    inputs: [simulate, render]
    agent: tabular
    episodes: 1000
    gamma: 0.5
    tabular: {bins_per_axis: 5, range_fraction: 0.5, learning_rate: 0.1}
  # Not the paper's method: the Table 1 network trained with cross-entropy on the oracle's
  # labels of the render stage's train frames (behaviour cloning), kept at its best val epoch:
  # the DQN's network and frames with the answer given, a reference for the DQN.
  supervised:
    kind: train
    inputs: [simulate, render]
    agent: supervised
    episodes: 10              # at most 10 epochs over the 7,140 train frames (~1 min each)
    early_stopping_patience: 3
    network:
      channels: [32, 64, 128]
      dense: [256, 128]
      dropout: 0.5
    learning_rate: 0.0003
    batch_size: 64
  evaluate:
    kind: evaluate
    inputs: [simulate, render, train, tabular, supervised]
    episodes: 30              # held-out closed-loop test scenes
    steps_per_episode: 100
    tolerance_mm: 0.5
    bootstrap_resamples: 1000
    policies:
      dqn: {kind: dqn, model: train}
      tabular: {kind: tabular, model: tabular}
      supervised: {kind: supervised, model: supervised}
      servo: {kind: visual_servo}
      random: {kind: random}
      oracle: {kind: oracle}
  report:
    kind: report
    inputs: [evaluate]
    sample_frames: 8
