"""The hand-eye equation ``A_k X = X B_k`` on relative motions: Tsai--Lenz, Park--Martin and
Daniilidis, and a refinement with a covariance and a verdict."""

from ._hand_eye import HAND_EYE_TANGENT_NAMES as HAND_EYE_TANGENT_NAMES
from ._hand_eye import HandEye as HandEye
from ._hand_eye import hand_eye as hand_eye
from ._linear import HAND_EYE_METHODS as HAND_EYE_METHODS
from ._linear import daniilidis as daniilidis
from ._linear import park_martin as park_martin
from ._linear import tsai_lenz as tsai_lenz
from ._motions import PAIRINGS as PAIRINGS
from ._motions import Motions as Motions
from ._motions import relative_motions as relative_motions
