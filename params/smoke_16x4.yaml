# Tiny grid on a second array geometry: one 16x4 monopolar grid at 1 kHz (FlexEMG-like), synthetic.
# The patch is the grid's default, 14x4 (rows shift by +/-1, the 4 columns are kept whole).
name: smoke_16x4
description: Smoke test of every model on a synthetic 1 x 16x4 monopolar array at 1 kHz.
grid:
  model: [cnn3d, capsnet3d, lda]
  augmentation: ["0", combined]
  subject: [1]
data:
  source: synthetic
  synthetic: {n_grids: 1, grid: [16, 4], recording: monopolar, fs: 1000, n_gestures: 4, n_repetitions: 5, movement_s: 1.6, rest_s: 0.6}
  duration_s: 0.6
  context_s: 0.1
preprocess: {high_hz: 450}
windows: {window_s: 0.2, step_s: 0.02}
augment: {n_train_masks: 2, n_test_masks: 3}
model_options:
  cnn3d: {width: 0.125}
  capsnet3d: {width: 0.0625}
train: {mode: sequence, epochs: 2, batch_size: 8, max_batches_per_epoch: 3, lr: 0.003}
evaluate: {offsets: center, batch_size: 16}
