"""``csaot bench train``, from a checkout: the code is csaot_dist/bench/train.py (its docstring says what it measures)."""

import sys

from csaot_dist.bench.train import main

if __name__ == "__main__":
    sys.exit(main())
