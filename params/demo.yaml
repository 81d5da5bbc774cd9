# The CPU demo: the paper's whole grid (both models x six augmentations) on one
# synthetic subject, sized so that `make demo` finishes in about 15 minutes on a
# 2-core laptop. Differences from the paper, all for CPU time and all logged:
# - 8 gestures instead of 65, one subject, recorded at 1024 Hz instead of 2048
#   (the 10-500 Hz band still fits; the models' temporal kernels and dilations
#   scale with fs, so receptive fields stay the same in seconds);
# - narrow models (width), and CNN3D with batch normalisation: without it the
#   narrow plain-ReLU CNN sits at chance for this step budget;
# - windows every 39 ms (40 samples) instead of 10 ms, and a fixed budget of
#   25 batches per epoch (250 steps), so every augmentation gets the same gradient steps;
# - the test protocol at the centre shift patch only (30 masks per rate as in the paper);
# - CNN3D trains in windows mode (batches of 128 single windows): in sequence mode
#   (8 whole segments a batch) its batch-norm statistics come from 8 segments and it
#   reached 0.35 instead of 0.64 accuracy for the same steps
#   (bench/compare_train_modes.py); CapsNet3D keeps the 10x cheaper sequence mode;
# - significance at the per-mask unit (stats.unit: mask): with one subject there is
#   no between-subject sample, so each rate's 30 test masks are compared with 0%,
#   where every mask is the empty mask and the sample is one value repeated: any
#   consistent drop is significant however small (the summary says so under each
#   table). The paper's unit is the subject (params/paper.yaml).
# - lda: the classic baseline (Hudgins time-domain features + RMS per electrode, LDA),
#   fitted in closed form on the same augmented space: seconds per run (bench/bench_lda.py).
# - Training modes at equal CPU time (bench/time_to_accuracy.py, docs/training_modes.md):
#   CNN3D did best in windows mode (0.49 held-out after 15 CPU s; span 4: 0.41, span 13:
#   0.27, sequence: chance), which it keeps. CapsNet3D did better in span mode, 13 windows
#   a span (0.64 after 35 CPU s; sequence 0.38; windows 0.28), at about sequence mode's
#   cost per step: it trains on 16 spans of 13 windows a step (208 windows, as the 8
#   segments of 26 windows a sequence-mode step held).
# - faults+combined (realistic contact faults in training, docs/faults.md) is not on the
#   axis: at this step budget it underfits (CNN3D 0.56 clean against combined's 0.82) and
#   is not yet more robust; three more runs would cost about 3 minutes of the demo.
name: demo
description: Paper grid on a synthetic subject, sized for a 2-core CPU.
grid:
  model: [cnn3d, capsnet3d, lda]
  augmentation: ["0", "0.1", "0.25", "0.5", "0.75", combined]
  subject: [1]
data:
  source: synthetic
  synthetic: {n_gestures: 8, fs: 1024, movement_s: 3.0, rest_s: 2.0}
  duration_s: 1.2
  context_s: 0.25
windows: {window_s: 0.2, step_s: 0.039}
augment: {n_train_masks: 6, n_test_masks: 30, mask_seed: 0}
model_options:
  cnn3d: {width: 0.25, batch_norm: true}
  capsnet3d: {width: 0.0625}
  lda: {zc_threshold: 0.01, ssc_threshold: 0.01, shrinkage: 0.1}
train: {mode: sequence, epochs: 10, batch_size: 8, max_batches_per_epoch: 25, lr: 0.004}
evaluate: {offsets: center, batch_size: 32}
stats: {unit: mask}
per_model:
  cnn3d:
    train: {mode: windows, batch_size: 128}
  capsnet3d:
    train: {mode: span, span_windows: 13, batch_size: 16}
# Contact faults (robustemg.faults.protocol) for the 0% and combined CNN3D: 8 fault types x
# 25/50% x the first test mask x 5 handlings at the centre patch. Measured with 2 masks: the
# fault protocol took 4.0x the run's dropout protocol (121 masks) on a loaded machine, so one
# mask keeps it near 2x that (docs/faults.md).
faults:
  enabled: true
  models: [cnn3d]
  augmentations: ["0", combined]
  rates: [0.25, 0.5]
  n_masks: 1
