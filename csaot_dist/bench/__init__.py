"""Throughput benchmarks, part of the package so that an installed ``csaot bench`` runs them.

Each module has ``main(argv)``; ``csaot bench NAME`` calls it, and ``scripts/bench_NAME.py`` wraps it
for a checkout. ``common`` holds what several share (the raw-env ceiling, one run of the full system,
the steady rate from MLflow); ``references`` the RLlib and CleanRL-style trainers they compare against.
Results and the commands that produced them: ``docs/benchmarks.md``.
"""
