"""`require_drawn_influences_fit`: Build Palette's refusal of drawn vertices with more influences than the profile blends."""

import numpy as np
import pytest

from vblend_addon.errors import InvalidRigError
from vblend_addon.influences import influences_from_dense
from vblend_addon.palette import require_drawn_influences_fit
from vblend_addon.profiles import custom_profile, get_profile

BONES = ["Root", "Spine", "Chest", "Neck", "Head"]

# Vertex 0: 1 influence; 1: 3 (Spine, Chest, Neck); 2: 5; 3: 3, drawn by no face.
DENSE = np.array(
    [
        [1.0, 0, 0, 0, 0],
        [0, 0.5, 0.3, 0.2, 0],
        [0.2, 0.2, 0.2, 0.2, 0.2],
        [0.4, 0.3, 0.3, 0, 0],
    ],
    np.float32,
)
INFLUENCES = influences_from_dense(DENSE)
CORNERS = np.array([0, 1, 2], np.int32)  # one triangle over vertices 0, 1, 2


def test_a_vertex_over_a_non_indexed_profile_is_named_with_its_bones_and_the_fit_faces_hint():
    with pytest.raises(InvalidRigError) as caught:
        require_drawn_influences_fit("Body", INFLUENCES, CORNERS, BONES, get_profile("D3D8_NONINDEXED_2"), False)
    assert str(caught.value) == (
        "Mesh 'Body': vertex 1 has 3 bone influences (Spine, Chest, Neck) but profile D3D8_NONINDEXED_2 blends at "
        "most 2 per vertex (2 vertices in all); cap them first with Limit Influences (vblend.limit_influences) "
        "(or Fit Faces, which reduces them inside each face)."
    )


def test_fit_faces_on_a_non_indexed_profile_refuses_nothing():
    require_drawn_influences_fit("Body", INFLUENCES, CORNERS, BONES, get_profile("D3D8_NONINDEXED_2"), True)


@pytest.mark.parametrize("fit_faces", [False, True])
def test_an_indexed_profile_refuses_with_or_without_fit_faces_and_without_the_hint(fit_faces):
    with pytest.raises(InvalidRigError) as caught:
        require_drawn_influences_fit("Body", INFLUENCES, CORNERS, BONES, get_profile("D3D_INDEXED_58"), fit_faces)
    message = str(caught.value)
    assert message.startswith("Mesh 'Body': vertex 2 has 5 bone influences (") and "(1 vertices in all)" in message
    assert "Fit Faces" not in message


def test_a_vertex_no_face_draws_is_not_counted():
    # Vertex 3 has 3 influences, over CUSTOM's 2, but no corner uses it.
    require_drawn_influences_fit("Body", INFLUENCES, np.array([0, 0, 0], np.int32), BONES, custom_profile(8, 2), False)
    with pytest.raises(InvalidRigError, match="vertex 3 has 3"):
        require_drawn_influences_fit("Body", INFLUENCES, np.array([0, 3, 0], np.int32), BONES, custom_profile(8, 2), False)


def test_within_the_profile_nothing_is_refused():
    require_drawn_influences_fit("Body", INFLUENCES, CORNERS, BONES, custom_profile(8, 5), False)
