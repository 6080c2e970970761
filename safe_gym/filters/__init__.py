"""The safety filter's rules, composed by ``safe_gym.SafetyFilterWrapper``.

admit:     ``ValueCheck`` (V now), ``Lookahead`` (V ahead through the black box),
           ``KeepsMoving`` (a look-ahead that keeps a way round the obstacle open)
intervene: ``NearestAdmissible`` (the default), ``CertificateAction``, ``SafestHold``,
           ``PreferredHold``
outside:   ``OutsideBox`` (a state outside the certificate's box)
training:  ``InterventionPenalty`` (a wrapper)
defaults:  ``PRESETS`` (per env id), ``UNVERIFIED_MARGIN``, ``UnverifiedCertificateWarning``
"""

from safe_gym.filters.admit import Lookahead, ValueCheck
from safe_gym.filters.defaults import PRESETS, UNVERIFIED_MARGIN, UnverifiedCertificateWarning, preset
from safe_gym.filters.holds import SafestHold
from safe_gym.filters.intervene import CertificateAction, NearestAdmissible
from safe_gym.filters.liveness import KeepsMoving
from safe_gym.filters.outside import OutsideBox
from safe_gym.filters.penalty import InterventionPenalty
from safe_gym.filters.prefer import PreferredHold

__all__ = ["PRESETS", "UNVERIFIED_MARGIN", "CertificateAction", "InterventionPenalty", "KeepsMoving", "Lookahead",
           "NearestAdmissible", "OutsideBox", "PreferredHold", "SafestHold", "UnverifiedCertificateWarning",
           "ValueCheck", "preset"]
