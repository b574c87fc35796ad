"""Registration of a partial RGB-D tuber cloud to its complete multi-view (SfM) twin, with no manual step.

With a push-pin in both clouds (the 3DPotatoTwin protocol): the pin head is found in each cloud as the
compact group of points whose chroma is far from the tuber's own skin (learnt per cloud, no colour
constants); the pins' centres and outward surface normals fix the alignment up to a rotation about the
pin normal. That rotation is searched (every ``step_deg``): each candidate is refined by coarse-to-fine
point-to-plane ICP and scored by its fit (trimmed RMSE, overlap), its skin colour (two-scale band-passed
grey, :mod:`host.registration.evidence`) and, for a view in the conveyor's belt frame, the belt contact
(the twin must stand on the belt under the view: the belt side is never seen). The best distinct
plausible rotations are refined fully and judged by the published coloured-ICP weighting (90 % colour,
10 % geometry); the winner is finished by the skin (``core.finish_parts``: coloured ICP on the skin
signals, averaged with the shape's optimum where the two agree within 2 deg). The margin to the best rival is kept:
two rotations that fit equally well are an ambiguity, reported as such.

Geometry-only candidates come from global registration (FPFH features + RANSAC) and from the principal
axes of both clouds (four proper sign flips). Without a pin (or when one cloud shows none) they are the
only candidates and the result is flagged ``certainty: "low"``; with a pin they are the independent
cross-check of the pin-guided choice.

Every result checks itself (:mod:`host.registration.checks`): fit, residuals against the clouds' own
noise, the margin of the chosen rotation over its rivals, the pins still together after ICP and of one
colour, agreement with the geometry-only choice; any failed check makes it ``trustworthy: false`` with
the reason. Modules: ``pin`` (finding the head), ``geometry`` (candidates, ICP, fit measures),
``evidence`` (skin colour, belt contact, the combined residual), ``checks``, ``core`` (``register``),
``cli`` (``python -m host register-twin``).

Outputs (``RegistrationResult.to_dict``): the 4x4 transform taking the partial cloud onto the twin,
inlier RMSE, one-way Chamfer distance (mean distance of the partial cloud's points to the twin), the
candidates and their scores, ``trustworthy``, ``reasons`` and ``quality``.
"""

from host.registration.core import RegistrationOptions, RegistrationResult, register
from host.registration.geometry import one_way_chamfer, rotation_error_deg
from host.registration.pin import Pin, find_pin

__all__ = [
    "Pin",
    "RegistrationOptions",
    "RegistrationResult",
    "find_pin",
    "one_way_chamfer",
    "register",
    "rotation_error_deg",
]
