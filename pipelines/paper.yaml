# The paper's configuration (Rajan & Vennila 2024, section 3.4, Tables 1 and 2): 128x128x3
# frames, the Table 1 CNN (8,515,524 parameters with the four actions), 1000 training episodes
# ("epochs"), batch 64, dropout 0.5, ReLU.
#
# Cost on 2 cores, measured over a few episodes and extrapolated: this file with 20 simulate
# episodes, 6 train episodes and learning_starts 64 (`fovea run pipelines/paper.yaml --until
# train -S stages.simulate.episodes=20 -S stages.train.episodes=6 -S
# stages.train.learning_starts=64`) ran the train stage in 18.9 s for 226 environment steps
# (~40 gradient steps; 2026-12-15, network.precision auto = bf16 on AMX, machine shared with
# another build): 0.084 s per environment step, acting, rendering, learning and the final
# evaluation included. 1000 episodes x at most 100 steps = 100,000 steps -> ~2.3 h, plus 20
# checkpoints of the ~2.5 GB replay buffer (seconds each). In fp32 the same measurement was
# 31.6 s (0.14 s per step, ~3.9 h; 2026-12-13, quiet machine). `make bench-net` in the same
# session: bf16 training step 443 ms median of 3 interleaved rounds (PyTorch bf16 autocast
# 1353 ms, fp32 1567 ms), batch-1 inference 3.6 ms.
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
  # The paper's simpler variant, tabular Q-learning (Eq. 10) on the binned marker offset.
  tabular:
    kind: train
    inputs: [simulate, render]
    agent: tabular
    episodes: 1000
    gamma: 0.5
    tabular: {bins_per_axis: 5, range_fraction: 0.5, learning_rate: 0.1}
  evaluate:
    kind: evaluate
    inputs: [simulate, render, train, tabular]
    episodes: 30              # held-out closed-loop test scenes
    steps_per_episode: 100
    tolerance_mm: 0.5
    bootstrap_resamples: 1000
    policies:
      dqn: {kind: dqn, model: train}
      tabular: {kind: tabular, model: tabular}
      servo: {kind: visual_servo}
      random: {kind: random}
      oracle: {kind: oracle}
  report:
    kind: report
    inputs: [evaluate]
    sample_frames: 8
