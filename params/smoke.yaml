# Tiny grid for the tests: it checks the plumbing only (notebooks, tracking, resume, summary,
# faults), not the paper's effect. With 2 epochs of 3 batches its narrow models stay at chance
# (0.25: 4 gestures) at every rate, so no dropout cost or augmentation gain shows; for the effect
# run params/demo.yaml. Measured on a 2-core AMD EPYC VM shared with other jobs (load average
# 8-11, 2026-12-22): cnn3d-aug0-s1 took 1.0-1.4 min, mostly kernel start, data and logging
# (training about 6 s); issue 30's try on the same machine: 0.9-5.1 min per run over the 4 runs.
name: smoke
description: "plumbing check only (tiny synthetic subject, 2 short epochs): accuracies sit at chance, 0.25, by design"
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
