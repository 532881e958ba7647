"""``csaot bench transport``, from a checkout: the code is csaot_dist/bench/transport.py (its docstring says what it measures)."""

import sys

from csaot_dist.bench.transport import main

if __name__ == "__main__":
    sys.exit(main())
