# The paper's grid on real recordings: FlexEMG subject 1 (Moin et al. 2018, GPL-3.0;
# `python -m robustemg data fetch flexemg --subject 1`, or `make demo-real`, puts it in
# data/flexemg; data.folder or $ROBUSTEMG_FLEXEMG point elsewhere). docs/flexemg.md.
# - one 16x4 monopolar array at 1 kHz; 4 held gestures (5 s each) and the trial's
#   leading rest as a fifth class; every span minus 0.5 s at both ends (4 s segments);
# - grid.session: the training session (1 or 3; run names cnn3d-aug0-s1-train3): each
#   run trains (and fits its z-score) on its session's 10 Train trials and is tested on
#   the Test trials of sessions 1, 2 and 3, each scored apart (per_mask.test_session);
# - band-pass 10-450 Hz (500 Hz is the Nyquist frequency at 1 kHz); no mains notch: on
#   these recordings it moved an RMS+LDA decoder by 0.0 points within session and
#   +1 to +3 points across sessions (bench/flexemg_notch.py, docs/flexemg.md);
# - 200 ms windows every 50 ms. NOT sized for a CPU yet: scoring costs in proportion to the
#   test data x masks x shifts, not to the window step (the trunk runs densely over each
#   segment). Measured 2026-12-22 on a 2-core AMD EPYC VM (load ~2), CNN3D as below: one test
#   session (10 trials, 200 s) at one mask and the centre patch takes 2.6 s, at a 50 or a
#   200 ms step alike; so one run's protocol (121 masks x 3 sessions x 3 shifts) is about
#   46 minutes, and the grid (36 runs, CapsNet3D's slower) hours: a GPU grid as it stands.
#   A CPU grid needs less test data (data.flexemg.trim_s), fewer masks or the centre patch
#   at test (evaluate.offsets: center; the cross-session table's clean per-shift scores are
#   computed apart), and fewer augmentations.
name: flexemg
description: Paper grid on FlexEMG subject 1 (real 16x4 recordings), both training sessions.
grid:
  model: [cnn3d, capsnet3d, lda]
  augmentation: ["0", "0.1", "0.25", "0.5", "0.75", combined]
  subject: [1]
  session: [1, 3]
data:
  source: flexemg
  context_s: 0.25
  flexemg: {trim_s: 0.5, include_rest: true, test_sessions: [1, 2, 3]}
preprocess: {low_hz: 10, high_hz: 450, notch_hz: null}
windows: {window_s: 0.2, step_s: 0.05}
augment: {n_train_masks: 6, n_test_masks: 30, mask_seed: 0}
model_options:
  cnn3d: {width: 0.25, batch_norm: true}
  capsnet3d: {width: 0.0625}
  lda: {zc_threshold: 0.01, ssc_threshold: 0.01, shrinkage: 0.1}
train: {mode: sequence, epochs: 6, batch_size: 8, max_batches_per_epoch: 20, lr: 0.004}
evaluate: {offsets: all, batch_size: 32}
stats: {unit: mask}
per_model:
  cnn3d:
    train: {mode: windows, batch_size: 128}
  capsnet3d:
    train: {mode: span, span_windows: 13, batch_size: 16}
faults:
  enabled: true
  models: [cnn3d]
  augmentations: ["0", combined]
  rates: [0.25, 0.5]
  n_masks: 1
