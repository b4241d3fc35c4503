# The paper's configuration (Rajan & Vennila 2024, section 3.4, Tables 1 and 2): 128x128x3
# frames, the Table 1 CNN (8,515,524 parameters with the four actions), 1000 training episodes
# ("epochs"), batch 64, dropout 0.5, ReLU.
#
# Cost on 2 cores (estimate, not a full run): `fovea bench net --resolution 128 --batch 64
# --threads 2` measured a training step at 654 ms median (3 steps) and batch-1 inference at
# 3.0 ms. 1000 episodes x 100 steps = 100,000 environment steps -> 25,000 gradient steps
# (train_every 4) ~ 4.5 h, plus ~0.2 h of acting and rendering: about 5 hours.
# pipelines/quick.yaml is the small default.
name: paper
seed: 2024
threads: 2
stages:
  simulate:
    kind: simulate
    episodes: 200
    steps_per_episode: 100    # 10 s of surgery per episode at 10 Hz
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
    train_every: 4
    target_update_every: 500
    loss: huber
    exploration: {initial: 1.0, final: 0.05, fraction: 0.3}
    eval_every: 50
    checkpoint_every: 50
