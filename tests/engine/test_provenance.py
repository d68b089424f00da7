"""Fingerprints of weights and faces: the same from Influences as from group rows, and sensitive to any change."""

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from vblend_addon.influences import influences_from_dense
from vblend_addon.provenance import fingerprint_from_influences, fingerprint_from_rows

FACES = (np.array([0, 3, 6], np.int64), np.array([0, 1, 2, 2, 1, 3], np.int32))


def _rows_in_blocks(dense: np.ndarray, block: int):
    rows = np.ascontiguousarray(dense.T)
    return (rows[i : i + block] for i in range(0, rows.shape[0], block))


@st.composite
def weights(draw):
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    dense = rng.random((draw(st.integers(0, 30)), draw(st.integers(0, 7)))).astype(np.float32)
    dense[rng.random(dense.shape) < draw(st.floats(0.0, 1.0))] = 0
    return dense


@settings(max_examples=200, deadline=None)
@given(weights(), st.sampled_from(["WEIGHT", "COLUMN"]), st.integers(1, 4), st.booleans())
def test_influences_and_group_rows_agree_whatever_the_slot_order(dense, order, block, with_faces):
    names = [f"bone{b}" for b in range(dense.shape[1])]
    faces = FACES if with_faces else None
    from_influences = fingerprint_from_influences(influences_from_dense(dense, order=order), names, faces)
    assert from_influences == fingerprint_from_rows(_rows_in_blocks(dense, block), names, dense.shape[0], faces)


def test_any_change_of_weight_membership_bone_name_or_face_changes_it():
    dense = np.array([[0.5, 0.5, 0.0], [1.0, 0.0, 0.0], [0.2, 0.3, 0.5], [0.0, 0.0, 1.0]], np.float32)
    names = ["a", "b", "c"]

    def of(d, n=names, faces=FACES):
        return fingerprint_from_influences(influences_from_dense(d), n, faces)

    base = of(dense)
    nudged = dense.copy()
    nudged[2, 1] = np.nextafter(np.float32(0.3), np.float32(1))  # one float32 step
    moved = dense.copy()
    moved[1] = [0.0, 1.0, 0.0]  # the same weight on another bone
    other_faces = (FACES[0], FACES[1][[0, 2, 1, 3, 4, 5]])
    changed = {of(nudged), of(moved), of(dense, ["a", "b", "d"]), of(dense, faces=other_faces), of(dense, faces=None)}
    assert base not in changed and len(changed) == 5
    assert of(dense.copy()) == base
