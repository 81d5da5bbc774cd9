# The CPU demo: the paper's whole grid (both models x six augmentations) on one
# synthetic subject sized for a 2-core laptop (`make demo`, about 15 minutes).
# Differences from the paper, all for CPU time: 12 gestures instead of 65,
# 1024 Hz instead of 2048 (the models' temporal kernels and dilations scale with fs),
# narrower models (width), a fixed budget of batches per epoch.
name: demo
description: Paper grid on a synthetic subject, sized for a 2-core CPU.
grid:
  model: [cnn3d, capsnet3d]
  augmentation: ["0", "0.1", "0.25", "0.5", "0.75", combined]
  subject: [1]
data:
  source: synthetic
  synthetic: {n_gestures: 12, fs: 1024, movement_s: 3.0, rest_s: 2.0}
  duration_s: 1.2
  context_s: 0.25
windows: {window_s: 0.2, step_s: 0.01}
augment: {n_train_masks: 6, n_test_masks: 30, mask_seed: 0}
model_options:
  cnn3d: {width: 0.25}
  capsnet3d: {width: 0.125}
train: {mode: sequence, epochs: 8, batch_size: 8, max_batches_per_epoch: 40, lr: 0.001}
evaluate: {offsets: all, batch_size: 32}
