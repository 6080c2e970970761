"""The quadruped: Gymnasium's MuJoCo Ant walking under a command-tracking policy
(``body``: the model as arrays; ``locomotion``: the env the low-level policy is
trained in; ``policy``: the shipped policy; its training scripts are in the repository's
``research/quadruped/``, outside the installed packages)."""
