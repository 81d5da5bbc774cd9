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
#   (bench/compare_train_modes.py); CapsNet3D keeps the 10x cheaper sequence mode.
name: demo
description: Paper grid on a synthetic subject, sized for a 2-core CPU.
grid:
  model: [cnn3d, capsnet3d]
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
train: {mode: sequence, epochs: 10, batch_size: 8, max_batches_per_epoch: 25, lr: 0.004}
evaluate: {offsets: center, batch_size: 32}
per_model:
  cnn3d:
    train: {mode: windows, batch_size: 128}
# Contact faults (robustemg.fault_protocol) for the 0% and combined CNN3D: 8 fault types x
# 25/50% x the first test mask x 5 handlings at the centre patch. Measured with 2 masks: the
# fault protocol took 4.0x the run's dropout protocol (121 masks) on a loaded machine, so one
# mask keeps it near 2x that (docs/faults.md).
faults:
  enabled: true
  models: [cnn3d]
  augmentations: ["0", combined]
  rates: [0.25, 0.5]
  n_masks: 1
