"""Gymnasium environments of safe-gym. Imports gymnasium, numpy, torch; never
``reach`` or ``safe_gym``. Registration of the ``safe_gym/...`` ids lives in
``safe_gym.registration``."""
