"""``python -m train {fit,validate} --config configs/recognition/nkm_n.yaml [--data.data_dir ...]``."""

from train.cli import main

if __name__ == "__main__":
    main()
