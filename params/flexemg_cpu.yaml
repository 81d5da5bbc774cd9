# FlexEMG subject 1 on a 2-core CPU: a subset of params/flexemg.yaml (read its header first)
# that runs in minutes rather than hours. Scoring costs in proportion to test data x masks x
# shifts (2.6 s per mask and test session for CNN3D at 4 s segments), so this file scores
#   - 2 s of each 5 s hold (data.flexemg.trim_s: 1.5; training reads the same 2 s),
#   - 10 test masks per rate instead of the paper's 30,
#   - the centre patch in the dropout protocol (the cross-session table's per-shift clean
#     scores are computed apart, at every shift), and the fault protocol at 25 % only,
# for the LDA and CNN3D at 0 % and combined augmentation, trained on session 1 and on
# session 3, each tested on the test trials of sessions 1, 2 and 3; the 0 % runs also train a
# centre-patch twin (trained without shift) for the cross-session table.
# `python -m robustemg grid params/flexemg_cpu.yaml` (data.folder, $ROBUSTEMG_FLEXEMG or
# `python -m robustemg data fetch flexemg --subject 1`), then `summary` on the same file.
name: flexemg_cpu
description: FlexEMG subject 1 (real 16x4), LDA and CNN3D at 0% and combined, CPU-sized.
grid:
  model: [lda, cnn3d]
  augmentation: ["0", combined]
  subject: [1]
  session: [1, 3]
data:
  source: flexemg
  context_s: 0.25
  flexemg: {trim_s: 1.5, include_rest: true, test_sessions: [1, 2, 3], centre_trained_twin: ["0"]}
preprocess: {low_hz: 10, high_hz: 450, notch_hz: null}
windows: {window_s: 0.2, step_s: 0.05}
augment: {n_train_masks: 6, n_test_masks: 10, mask_seed: 0}
model_options:
  cnn3d: {width: 0.25, batch_norm: true}
  lda: {zc_threshold: 0.01, ssc_threshold: 0.01, shrinkage: 0.1}
train: {mode: windows, epochs: 6, batch_size: 128, max_batches_per_epoch: 20, lr: 0.004}
evaluate: {offsets: center, batch_size: 32}
stats: {unit: mask}
faults:
  enabled: true
  models: [cnn3d]
  augmentations: ["0", combined]
  rates: [0.25]
  n_masks: 1
