"""``csaot bench profile``, from a checkout: the code is csaot_dist/bench/profile_system.py (its docstring says what it measures)."""

import sys

from csaot_dist.bench.profile_system import main

if __name__ == "__main__":
    sys.exit(main())
