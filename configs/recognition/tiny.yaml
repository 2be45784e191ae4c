# Tiny end-to-end case for tests and smoke runs: NKM x N with K = 16, 12 x 12 crops and 4 x 4 patches (P = 128).
model:
  learner: nkm
  coder: n
  n_components: 16
  patch_size: 4
  crop_size: 12
  n_channels: 8
  alpha: 0.5
  n_nonzero_coefs: 5
  tau: 0.0
  C: 0.01
  zca_eps: 0.1
  max_train_patches: 20000
  learner_kwargs: {}
  chunk_size: 256
  seed: 0
data:
  data_dir: ../shared/cornell
  split: image
  n_folds: 4
  fold: 0
  seed: 0
  batch_size: 32
  num_workers: 0
trainer:
  accelerator: cpu
  devices: 1
  max_epochs: 4
  num_sanity_val_steps: 0
  log_every_n_steps: 1
  enable_checkpointing: true
  enable_model_summary: false
  logger:
    class_path: lightning.pytorch.loggers.CSVLogger
    init_args:
      save_dir: runs/recognition
      name: tiny
  callbacks:
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:
        save_last: true
        save_top_k: 1           # the newest epoch (no monitor); with 0, Lightning 2.6 writes last.ckpt only when the run ends
        every_n_epochs: 1
        save_on_train_epoch_end: true
