# Tiny 3-subject grid: the summary's subject-unit tables (Mann-Whitney and the paired
# Wilcoxon signed-rank test) on a few seconds of training per run. With 3 subjects per
# side no test can reach significance after Bonferroni over 4 rates (Mann-Whitney's
# smallest two-sided p is 2/C(6,3) = 0.1, the signed-rank test's 2/2^3 = 0.25): the
# resolution line under each table says so. CNN3D with batch normalisation in windows
# mode: the smoke grid's plain narrow CNN stays at chance for this step budget, and
# constant samples would test nothing.
name: smoke3
description: Subject-unit significance tables on three tiny synthetic subjects.
grid:
  model: [cnn3d]
  augmentation: ["0", combined]
  subject: [1, 2, 3]
data:
  source: synthetic
  synthetic: {n_gestures: 4, n_repetitions: 5, fs: 1024, movement_s: 1.6, rest_s: 0.6}
  duration_s: 0.6
  context_s: 0.1
windows: {window_s: 0.2, step_s: 0.02}
augment: {n_train_masks: 2, n_test_masks: 3}
model_options:
  cnn3d: {width: 0.25, batch_norm: true}
train: {mode: windows, epochs: 4, batch_size: 64, max_batches_per_epoch: 6, lr: 0.004}
evaluate: {offsets: center, batch_size: 16}
stats: {unit: subject}
