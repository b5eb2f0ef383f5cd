"""A placeholder for SAPIEN's BRDF lookup table, bound to cameras of the ``minimal`` shader pack.

SAPIEN's renderer computes a BRDF lookup table before the first picture of every process: a compute shader that
takes 6-11 s on lavapipe, most of the start-up of a test process, an evaluation worker or a corpus worker. The
``minimal`` shader pack declares the table and never samples it, so a 1 x 1 texture bound in its place gives the
same pictures, bit for bit (``tests/sim/test_fusion_on_cameras.py``), and the table is never computed. The
``default`` pack samples it for its lighting: its cameras keep SAPIEN's table.
"""

from __future__ import annotations

import numpy as np
import sapien

_PLACEHOLDER: list = []


def skip_brdf_lut(camera: sapien.render.RenderCameraComponent) -> None:
    """Bind the placeholder table to one camera (of the ``minimal`` pack) before its first picture."""
    if not _PLACEHOLDER:
        _PLACEHOLDER.append(sapien.render.RenderTexture(np.zeros((1, 1, 4), np.float32), dim=2,
                                                        format="R32G32B32A32Sfloat"))
    camera.set_texture("BRDFLUT", _PLACEHOLDER[0])
