# The paper's configuration (pipelines/paper.yaml: the same scenes, frames, Table 1 network,
# batch 64, dropout 0.5, gamma 0.9 and evaluation) trained by another learner than the paper's
# plain epsilon-greedy DQN: DQfD demonstrations (Hester et al. 2018: the render train split,
# half of every mini-batch, a margin loss weighted 3, 2000 pre-training steps on them alone),
# Double DQN, a learning rate of 3e-4 decaying to a fifth, exploration from epsilon 0.5,
# best-val model selection (every 10 episodes, on 512 val frames) and 100 episodes. Not the
# paper's recipe; the results page shows both and says which is which. Why each choice, the
# variants tried, what they scored and what they were judged on:
# docs/results/paper-plus/notes.md.
name: paper-plus
description: "The paper's configuration (the same scenes, frames, Table 1 network and evaluation) with a better learner than the paper's: DQfD demonstrations with pre-training, Double DQN and best-val model selection. Not the paper's recipe."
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
    episodes: 100             # Table 2: 1000 epochs; see docs/results/paper-plus/notes.md
    episodes_per_round: 2
    network:
      channels: [32, 64, 128] # Table 1
      dense: [256, 128]
      dropout: 0.5            # Table 2
    batch_size: 64            # Table 2
    gamma: 0.9
    learning_rate: 0.0003
    learning_rate_final_fraction: 0.2
    double_dqn: true
    buffer_size: 50000        # ~2.5 GB of 128x128 frames
    learning_starts: 1000
    train_every: 6            # ~5 replays per transition (SB3: 8 at batch 32, train_freq 4)
    target_update_every: 500
    loss: huber
    lost_marker_penalty_mm: auto
    exploration: {initial: 0.5, final: 0.05, fraction: 0.3}
    demonstrations: {share: 0.5, margin_mm: 0.1, weight: 3.0, pretrain_steps: 2000}
    model_selection: best_val
    eval_every: 10
    eval_frames: 512
    checkpoint_every: 100     # each checkpoint writes the ~1.5 GB replay buffer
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
