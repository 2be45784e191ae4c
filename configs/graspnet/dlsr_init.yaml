# GraspNet (dlsr_torch.graspnet) from stacked DLSR dictionaries (NKM atoms, ST coders) in its first two layers.
# python -m train.graspnet fit --config configs/graspnet/dlsr_init.yaml
# Same network, data, folds and training budget as configs/graspnet/random_init.yaml.
seed_everything: 0
trainer:
  max_epochs: 40
  accelerator: auto
  devices: 1
  log_every_n_steps: 4
  num_sanity_val_steps: 0
  default_root_dir: runs/graspnet/dlsr_init
model:
  init: dlsr
  k1: 32
  k2: 32
  tau1: 0.25
  tau2: 0.25
  head_channels: 32
  lr: 0.003
  weight_decay: 0.0001
  stack_windows: 1000
  learner_iter: 20
  seed: 0
data:
  data_dir: ../shared/cornell
  split: image
  n_folds: 5
  fold: 0
  seed: 0
  view_size: 320
  scale: 0.25
  batch_size: 8
