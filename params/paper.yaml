# The paper's grid on the real database (Malesevic et al. 2021), for a GPU:
# 19 subjects (subject 5 is corrupt) x 3 models x 6 augmentations = 342 runs
# (the networks and the LDA baseline, which costs seconds per run).
# Point data.folder (or $ROBUSTEMG_DATA) at the folder with s1.mat..s20.mat.
# Settings the paper does not state (epochs, batch size, learning-rate schedule)
# are our choices and are logged with every run.
# Significance at the paper's unit, the subject: each subject's 0% accuracy against
# its 30-mask mean at each rate (n = 19 per side), Mann-Whitney U as the paper, and
# the paired Wilcoxon signed-rank test beside it.
# Training modes (docs/training_modes.md, bench/time_to_accuracy.py): at equal CPU time
# on the demo subject, CapsNet3D in span mode (13 windows a span) reached 0.64 held-out
# accuracy against 0.38 in sequence mode and 0.28 in windows mode, and CNN3D in windows
# mode 0.49 against 0.41 (span 4), 0.27 (span 13) and chance (sequence); so CapsNet3D
# trains on 64 spans of 13 windows a step and CNN3D on 824 single windows, both about
# the 8 segments x 103 windows a sequence-mode step held. At paper size, k = 13 keeps
# most of the trunk reuse (CapsNet3D 2.7 training GFLOP a window against 1.4 in sequence
# mode and 20 in windows mode, bench/grid_cost.py); the grid's cost is in docs/cost.md.
name: paper
description: Tyacke et al. grid on the Malesevic et al. 2021 HD-sEMG database.
grid:
  model: [cnn3d, capsnet3d, lda]
  augmentation: ["0", "0.1", "0.25", "0.5", "0.75", combined]
  subject: [1, 2, 3, 4, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15, 16, 17, 18, 19, 20]
data:
  source: database
  folder: null
  duration_s: 1.2
  context_s: 0.25
  labels: adjusted
preprocess: {low_hz: 10.0, high_hz: 500.0, order: 4, train_repetitions: [1, 3, 4], test_repetitions: [2, 5]}
windows: {window_s: 0.2, step_s: 0.01}
augment: {n_train_masks: 6, n_test_masks: 30, mask_seed: 0, mask_grids: shared, train_offsets: all}
model_options:
  cnn3d: {width: 1.0}
  capsnet3d: {width: 1.0}
  lda: {zc_threshold: 0.01, ssc_threshold: 0.01, shrinkage: 0.1}
  scale_time_with_fs: true
train: {mode: span, span_windows: 13, epochs: 30, batch_size: 64, lr: 0.001, lr_decay: 0.95, device: auto}
evaluate: {offsets: all, batch_size: 8}
stats: {unit: subject}
per_model:
  cnn3d:
    train: {mode: windows, batch_size: 824}
