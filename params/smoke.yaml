# Tiny grid for the tests: seconds per run on a laptop CPU.
name: smoke
description: Smoke test of the pipeline on a tiny synthetic subject.
grid:
  model: [cnn3d, capsnet3d]
  augmentation: ["0", combined]
  subject: [1]
data:
  source: synthetic
  synthetic: {n_gestures: 4, n_repetitions: 5, fs: 1024, movement_s: 1.6, rest_s: 0.6}
  duration_s: 0.6
  context_s: 0.1
windows: {window_s: 0.2, step_s: 0.02}
augment: {n_train_masks: 2, n_test_masks: 3}
model_options:
  cnn3d: {width: 0.125}
  capsnet3d: {width: 0.0625}
train: {mode: sequence, epochs: 2, batch_size: 8, max_batches_per_epoch: 3, lr: 0.003}
evaluate: {offsets: center, batch_size: 16}
