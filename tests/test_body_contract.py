"""The body/ part of the data contract (hoi/body.py): per-frame meshes of one topology, as PLYs or one body.npz;
every violation an InputError naming the file."""
import shutil

import numpy as np
import pytest
import trimesh
from hoi.body import load_body
from hoi.contract import InputError, load_sequence

T = 16  # frames of tiny_seq


def _mesh(t: int):
    """A tetrahedron moving along x, four vertices, four faces."""
    v = np.array([[0, 0, 3.0], [0.2, 0, 3.0], [0, 0.2, 3.0], [0, 0, 3.2]]) + [0.01 * t, 0, 0]
    f = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
    return v, f


@pytest.fixture
def seq_copy(tiny_seq, tmp_path):
    root = tmp_path / "seq"
    shutil.copytree(tiny_seq, root)
    return root


def _write_plys(root, n=T, change=None):
    (root / "body").mkdir()
    for t in range(n):
        v, f = _mesh(t)
        if change is not None:
            v, f = change(t, v, f)
        trimesh.Trimesh(v, f, process=False).export(root / "body" / f"{t:05d}.ply")


def _write_npz(root, **arrays):
    v = np.stack([_mesh(t)[0] for t in range(T)])
    np.savez(root / "body.npz", **{"vertices": v, "faces": _mesh(0)[1], **arrays})


def test_body_npz_and_body_plys_read_the_same_meshes(seq_copy, tmp_path):
    assert load_sequence(seq_copy).body is None
    _write_npz(seq_copy)
    a = load_sequence(seq_copy).body
    assert (a.n_frames, a.n_vertices, len(a.faces)) == (T, 4, 4)
    (seq_copy / "body.npz").unlink()
    _write_plys(seq_copy)
    b = load_sequence(seq_copy).body
    np.testing.assert_array_equal(a.faces, b.faces)
    for t in (0, 7, 15):
        np.testing.assert_allclose(a.vertices(t), b.vertices(t), atol=1e-6)
        np.testing.assert_allclose(b.vertices(t), _mesh(t)[0], atol=1e-6)  # vertex order kept (unprocessed)


@pytest.mark.parametrize("case, message", [
    ("frames", "15 frames for 16"),
    ("shape", "expected [T, V, 3]"),
    ("nan", "NaN or infinity (frame 3)"),
    ("faces_range", "out of range for 4 vertices"),
    ("faces_float", "expected integer"),
    ("faces_missing", "missing array(s) ['faces']"),
    ("not_npz", "cannot read as .npz"),
])
def test_bad_body_npz_is_refused_naming_the_file(seq_copy, case, message):
    v = np.stack([_mesh(t)[0] for t in range(T)])
    f = _mesh(0)[1]
    path = seq_copy / "body.npz"
    if case == "frames":
        np.savez(path, vertices=v[:15], faces=f)
    elif case == "shape":
        np.savez(path, vertices=v[..., :2], faces=f)
    elif case == "nan":
        v[3, 1, 0] = np.nan
        np.savez(path, vertices=v, faces=f)
    elif case == "faces_range":
        np.savez(path, vertices=v, faces=f + 1)
    elif case == "faces_float":
        np.savez(path, vertices=v, faces=f.astype(float))
    elif case == "faces_missing":
        np.savez(path, vertices=v)
    else:
        path.write_bytes(b"not a zip file at all")
    with pytest.raises(InputError) as e:
        load_sequence(seq_copy)
    assert str(path) in str(e.value) and message in str(e.value)


def _drop_vertex(t, v, f):
    return (v[:3], f[:1]) if t == 5 else (v, f)


def _other_faces(t, v, f):
    return (v, f[:, ::-1]) if t == 5 else (v, f)


def _infinite(t, v, f):
    if t == 5:
        v = v.copy()
        v[0, 2] = np.inf
    return v, f


@pytest.mark.parametrize("change, message", [
    (_drop_vertex, "has 3 vertices, the first frame's has 4"),
    (_other_faces, "faces differ from the first frame's"),
    (_infinite, "NaN or infinity"),
])
def test_bad_body_ply_is_refused_naming_the_file(seq_copy, change, message):
    _write_plys(seq_copy, change=change)
    with pytest.raises(InputError) as e:
        load_sequence(seq_copy)
    assert str(seq_copy / "body" / "00005.ply") in str(e.value) and message in str(e.value)
    # without check_masks only the first mesh is read at load; the bad one is refused when it is read
    body = load_sequence(seq_copy, check_masks=False).body
    body.vertices(4)
    with pytest.raises(InputError, match="00005.ply"):
        body.vertices(5)


def test_body_ply_count_unreadable_file_and_both_forms(seq_copy):
    _write_plys(seq_copy, n=T - 1)
    with pytest.raises(InputError, match=r"body: 15 body meshes for 16 frames"):
        load_sequence(seq_copy)
    (seq_copy / "body" / f"{T - 1:05d}.ply").write_bytes(b"ply\nformat nonsense\n")
    with pytest.raises(InputError, match=r"00015.ply: cannot read body mesh"):
        load_sequence(seq_copy)
    shutil.rmtree(seq_copy / "body")
    _write_plys(seq_copy)
    _write_npz(seq_copy)
    with pytest.raises(InputError, match="both body/ and body.npz"):
        load_sequence(seq_copy)
    with pytest.raises(InputError, match="no such body file"):
        load_body(seq_copy / "nothing.npz")


@pytest.mark.parametrize("faces, vertices, message", [
    # 40 million faces in a few hundred KB of zip: refused from the .npy header, before anything is decompressed
    (np.zeros((40_000_000, 3), np.int8), None, "40000000 faces a frame; at most"),
    (np.array([[0, 0, 1], [0, 1, 2]]), None, "face 0 repeats a vertex"),
    (np.array([[0, 1, 2]]), np.zeros((T, 3, 3)), "has no area"),
])
def test_a_huge_or_degenerate_body_is_refused_naming_the_file(seq_copy, faces, vertices, message):
    v = vertices if vertices is not None else np.stack([_mesh(t)[0] for t in range(T)])
    np.savez_compressed(seq_copy / "body.npz", vertices=v, faces=faces)
    assert (seq_copy / "body.npz").stat().st_size < 1_000_000
    with pytest.raises(InputError) as e:
        load_sequence(seq_copy)
    assert str(seq_copy / "body.npz") in str(e.value) and message in str(e.value)
