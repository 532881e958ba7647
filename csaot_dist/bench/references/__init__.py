"""Reference trainers on the same env for ``csaot bench train``: RLlib PPO (``rllib``, the ``bench``
extra) and a CleanRL-style single-file PPO (``cleanrl``); ``common`` wraps the env for both."""
