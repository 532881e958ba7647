"""``csaot bench wire``, from a checkout: the code is csaot_dist/bench/wire.py (its docstring says what it measures)."""

import sys

from csaot_dist.bench.wire import main

if __name__ == "__main__":
    sys.exit(main())
