# Trottier et al. 2017 (WACV), Table 1: dictionary R (row) x coder N (the dictionary's natural coder) (column), K = 300.
model:
  learner: r
  coder: n
  n_components: 300       # paper
  patch_size: 6           # paper
  crop_size: 24           # paper
  n_channels: 8           # paper: R, G, B, gray, depth, Nx, Ny, Nz
  alpha: 0.5              # not given by the paper (see configs/README.md)
  n_nonzero_coefs: 5      # not given by the paper
  tau: 0.0                # not given by the paper
  C: 0.01                 # not given by the paper
  zca_eps: 0.1            # not given by the paper (Coates, Lee, Ng 2011)
  patch_norm: standardize # not given by the paper: each patch standardized on its own before ZCA (configs/README.md)
  patch_norm_eps: 0.1     # not given by the paper
  max_train_patches: 200000
  learner_kwargs: {}
  chunk_size: 256
  seed: 0
data:
  data_dir: ../shared/cornell
  split: image
  n_folds: 5
  fold: 0
  seed: 0
  batch_size: 64
  num_workers: 0
trainer:
  accelerator: auto
  devices: 1
  max_epochs: 4           # 3 + model.dictionary_epochs (default 1)
  num_sanity_val_steps: 0
  enable_checkpointing: true
  logger:
    class_path: lightning.pytorch.loggers.CSVLogger
    init_args:
      save_dir: runs/recognition
      name: r_n
  callbacks:
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:
        save_last: true
        save_top_k: 1           # the newest epoch (no monitor); with 0, Lightning 2.6 writes last.ckpt only when the run ends
        every_n_epochs: 1
        save_on_train_epoch_end: true
