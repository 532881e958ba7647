"""``csaot ablations``, from a checkout: the code is csaot_dist/evaluate/ablations.py (its docstring says what it measures)."""

import sys

from csaot_dist.evaluate.ablations import main

if __name__ == "__main__":
    sys.exit(main())
