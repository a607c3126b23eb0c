"""The optional `body/` of a sequence: per-frame posed meshes of the human target, one fixed topology, in the camera
frame. What any body estimator exports (a fitted SMPL / SMPL-X mesh, for example); the project needs no body model,
it uses the meshes as given.

Either
    body/00000.ply ...      one mesh per frame (read with trimesh, unprocessed, so its vertex order is kept)
or
    body.npz                vertices [T, V, 3] float, faces [F, 3] int

Validated like the rest of the contract (every violation an InputError naming the file): one mesh per frame, the
same vertex count and the same faces in every frame, face indices in range, finite vertices.
"""
from __future__ import annotations

import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import InputError
from .frame_order import list_plys

MAX_VERTICES = 200_000  # per frame; SMPL has 6,890, SMPL-X 10,475
MAX_FACES = 400_000


@dataclass
class Body:
    """The validated mesh sequence. `vertices(t)` reads frame t (the PLY form is read on demand and checked again
    against frame 0's topology; the npz form is held in memory, float32)."""

    source: Path  # body/ or body.npz
    faces: np.ndarray  # [F, 3] int64
    n_vertices: int
    n_frames: int
    files: list[Path] | None = None  # body/*.ply, or None for body.npz
    _vertices: np.ndarray | None = field(default=None, repr=False)  # [T, V, 3] of body.npz

    def vertices(self, t: int) -> np.ndarray:
        """[V, 3] float64, camera coordinates."""
        if self._vertices is not None:
            return self._vertices[t].astype(np.float64)
        v, f = _read_mesh(self.files[t])
        _same_topology(self.files[t], v, f, self.n_vertices, self.faces)
        return v

    def all_vertices(self) -> np.ndarray:
        """[T, V, 3]."""
        return np.stack([self.vertices(t) for t in range(self.n_frames)])


def find_body(root: Path) -> Path | None:
    """body/ or body.npz of a sequence directory, whichever is there (both is an error: which one is meant?)."""
    d, z = root / "body", root / "body.npz"
    if d.is_dir() and z.exists():
        raise InputError(f"{root}: both body/ and body.npz given; keep one")
    return d if d.is_dir() else z if z.exists() else None


def load_body(path: str | Path, n_frames: int | None = None, check_all: bool = True) -> Body:
    """Open and validate body/ (a directory of PLYs) or body.npz. n_frames: the sequence's frame count, which the
    meshes must match. check_all: read every PLY now (else only the first; the rest are checked as they are read)."""
    path = Path(path)
    if path.is_dir():
        files = list_plys(path)
        if not files:
            raise InputError(f"{path}: no meshes (expected 00000.ply ...)")
        if n_frames is not None and len(files) != n_frames:
            raise InputError(f"{path}: {len(files)} body meshes for {n_frames} frames; one mesh per frame")
        v0, faces = _read_mesh(files[0])
        _check_sizes(files[0], len(v0), len(faces))
        _check_faces(files[0], faces, len(v0))
        _check_area(files[0], v0, faces)
        for f in files[1:] if check_all else ():
            v, fc = _read_mesh(f)
            _same_topology(f, v, fc, len(v0), faces)
        return Body(path, faces, len(v0), len(files), files=files)
    if not path.is_file():
        raise InputError(f"{path}: no such body file or directory")
    try:
        shapes = _npz_shapes(path)
        v_shape, f_shape = shapes.get("vertices", (0,)), shapes.get("faces", ())
        if "vertices" in shapes and (len(v_shape) != 3 or v_shape[2] != 3):
            raise InputError(f"{path}: 'vertices' has shape {v_shape}; expected [T, V, 3]")
        if n_frames is not None and v_shape[0] != n_frames:
            raise InputError(f"{path}: 'vertices' has {v_shape[0]} frames for {n_frames} frames of the sequence")
        _check_sizes(path, int(np.prod(v_shape[1:])) // 3, int(np.prod(f_shape)) // 3)
        with np.load(path, allow_pickle=False) as z:
            missing = [k for k in ("vertices", "faces") if k not in z.files]
            if missing:
                raise InputError(f"{path}: missing array(s) {missing}; expected vertices [T, V, 3] and faces [F, 3]")
            verts, faces = z["vertices"], z["faces"]
    except InputError:
        raise
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as e:
        raise InputError(f"{path}: cannot read as .npz ({type(e).__name__}: {e})") from None
    if verts.ndim != 3 or verts.shape[2] != 3 or verts.shape[0] == 0 or verts.shape[1] == 0:
        raise InputError(f"{path}: 'vertices' has shape {verts.shape}; expected [T, V, 3] with T, V > 0")
    if not np.issubdtype(verts.dtype, np.number) or np.issubdtype(verts.dtype, np.complexfloating):
        raise InputError(f"{path}: 'vertices' has dtype {verts.dtype}; expected float")
    if n_frames is not None and verts.shape[0] != n_frames:
        raise InputError(f"{path}: 'vertices' has {verts.shape[0]} frames for {n_frames} frames of the sequence")
    bad = ~np.isfinite(verts).reshape(len(verts), -1).all(1)
    if bad.any():
        raise InputError(f"{path}: 'vertices' holds NaN or infinity (frame {int(np.nonzero(bad)[0][0])})")
    if not np.issubdtype(faces.dtype, np.integer):
        raise InputError(f"{path}: 'faces' has dtype {faces.dtype}; expected integer vertex indices")
    faces = faces.astype(np.int64)
    _check_faces(path, faces, verts.shape[1])
    _check_area(path, verts[0], faces)
    return Body(path, faces, verts.shape[1], verts.shape[0], _vertices=verts.astype(np.float32))


def _read_mesh(path: Path) -> tuple[np.ndarray, np.ndarray]:
    import trimesh

    try:
        # process=False: trimesh would otherwise merge and reorder vertices, and the topology would not be the file's
        mesh = trimesh.load(path, file_type="ply", process=False, force="mesh")
        v = np.asarray(mesh.vertices, dtype=np.float64)
        f = np.asarray(mesh.faces, dtype=np.int64)
    except Exception as e:  # trimesh raises many kinds
        raise InputError(f"{path}: cannot read body mesh ({type(e).__name__}: {e})") from None
    if v.ndim != 2 or v.shape[1] != 3 or len(v) == 0:
        raise InputError(f"{path}: body mesh has no vertices")
    if not np.isfinite(v).all():
        raise InputError(f"{path}: body mesh vertices hold NaN or infinity")
    return v, f.reshape(-1, 3) if f.size else np.zeros((0, 3), np.int64)


def _check_faces(path: Path, faces: np.ndarray, n_vertices: int) -> None:
    if faces.ndim != 2 or faces.shape[1] != 3 or len(faces) == 0:
        raise InputError(f"{path}: faces have shape {faces.shape}; expected [F, 3] triangles with F > 0")
    if faces.min() < 0 or faces.max() >= n_vertices:
        raise InputError(f"{path}: face indices {int(faces.min())}..{int(faces.max())} out of range for "
                         f"{n_vertices} vertices")
    repeated = (faces[:, 0] == faces[:, 1]) | (faces[:, 1] == faces[:, 2]) | (faces[:, 0] == faces[:, 2])
    if repeated.any():
        raise InputError(f"{path}: face {int(np.nonzero(repeated)[0][0])} repeats a vertex; every face must be a "
                         f"triangle of three vertices")


def _check_area(path: Path, vertices: np.ndarray, faces: np.ndarray) -> None:
    """A mesh with no area (every vertex in one place, or on a line) gives the person no shape and the avatar
    nowhere to put its Gaussians: refused now, not when the last stage of a job gets to it."""
    a, b, c = (np.asarray(vertices, np.float64)[faces[:, i]] for i in range(3))
    if not (np.linalg.norm(np.cross(b - a, c - a), axis=1) > 0).any():
        raise InputError(f"{path}: the first frame's body mesh has no area (its vertices coincide or are collinear)")


def _check_sizes(path: Path, n_vertices: int, n_faces: int) -> None:
    """Bounds on the mesh read before its arrays are (an npz is a zip: a few KB can decompress to gigabytes)."""
    if n_vertices > MAX_VERTICES or n_faces > MAX_FACES:
        raise InputError(f"{path}: {n_vertices} vertices and {n_faces} faces a frame; at most {MAX_VERTICES} and "
                         f"{MAX_FACES} (a body model's mesh has about 7,000-11,000 vertices)")


def _npz_shapes(path: Path) -> dict[str, tuple]:
    """The shapes of an npz's arrays from their .npy headers, without decompressing the data."""
    shapes = {}
    with zipfile.ZipFile(path) as z:
        for info in z.infolist():
            if not info.filename.endswith(".npy"):
                continue
            with z.open(info) as f:
                version = np.lib.format.read_magic(f)
                shape, _, _ = (np.lib.format.read_array_header_1_0(f) if version == (1, 0)
                               else np.lib.format.read_array_header_2_0(f))
            shapes[info.filename[:-4]] = shape
    return shapes


def _same_topology(path: Path, v: np.ndarray, f: np.ndarray, n_vertices: int, faces: np.ndarray) -> None:
    if len(v) != n_vertices:
        raise InputError(f"{path}: body mesh has {len(v)} vertices, the first frame's has {n_vertices}; the "
                         f"topology must be the same in every frame")
    if f.shape != faces.shape or not np.array_equal(f, faces):
        raise InputError(f"{path}: body mesh faces differ from the first frame's; the topology must be the same in "
                         f"every frame")


def body_to_npz(body: Body) -> Path:
    """body/ as PLYs rewritten as one body.npz beside it (body/<name>/ as body/<name>.npz), the PLYs removed: the
    service keeps a target's meshes as one job-wide file. float32, as the pipeline reads either form."""
    import shutil

    if body.files is None:
        return body.source
    out = body.source.parent / f"{body.source.name}.npz"
    part = out.with_name(f".{out.name}.part")
    with part.open("wb") as f:
        np.savez(f, vertices=body.all_vertices().astype(np.float32), faces=body.faces.astype(np.int32))
    shutil.rmtree(body.source)
    part.rename(out)
    return out
