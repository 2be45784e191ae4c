"""``python -m train {fit,validate} --config configs/recognition/nkm_n.yaml [--data.data_dir ...]``.

The library's own errors (bad data, a config that cannot train, a checkpoint of a finished run)
end the command with one line, ``error: <message>``, and exit status 2, as ``dlsr-grasp`` does;
anything else keeps its traceback."""

import sys

from dlsr_torch.errors import DLSRError
from train.cli import main

if __name__ == "__main__":
    try:
        main()
    except DLSRError as exc:
        print(f"error: {exc}", file=sys.stderr)
        sys.exit(2)
