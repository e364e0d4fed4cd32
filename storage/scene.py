"""The scene format ``depfusion-scene/1``: reading, validation and writing.

A scene is a directory::

    SCENE/scene.json
    SCENE/images/<cam>.png            8-bit RGB (PNG or JPEG)
    SCENE/pairs/<cami>-<camj>.npz     xi (N,2) float32, xj (N,2) float32
    SCENE/gt/...                      optional ground truth, never read by fusion

See ``docs/scene-format.md`` for the full description. :func:`load_scene`
checks everything it can and raises one :class:`SceneError` listing every
problem, each naming the file, the field and the value.
"""

from __future__ import annotations

import json
import reprlib
from dataclasses import dataclass, field, replace
from pathlib import Path, PurePosixPath
from typing import Iterable

import numpy as np

from . import images
from .arrays import ArrayFileError, load_npz
from .errors import InputError

__all__ = [
    "FORMAT",
    "Camera",
    "Pair",
    "Scene",
    "Problem",
    "SceneError",
    "load_scene",
    "write_scene",
    "read_matches",
    "write_matches",
    "read_pair_disparity",
    "path_problem",
    "is_scene_folder",
]

FORMAT = "depfusion-scene/1"
ROTATION_TOLERANCE = 1e-6
MAX_IMAGE_SIDE = 1 << 16  # pixels; an image has at most images.MAX_IMAGE_PIXELS in all
MAX_SCENE_JSON_BYTES = 64 << 20  # a scene.json of 100 000 cameras is about 60 MB
#: The largest magnitude of a calibration number (K, R, C, homographies, bounds): far beyond any real
#: one, and small enough that the geometry's products of a few such numbers stay finite.
MAX_MAGNITUDE = 1e15


_SHORT = reprlib.Repr()  # a value as a message shows it: bounded in depth and length, whatever the input
_SHORT.maxlevel, _SHORT.maxlist, _SHORT.maxdict, _SHORT.maxstring, _SHORT.maxother = 4, 8, 8, 160, 160


@dataclass(frozen=True)
class Problem:
    """One thing wrong with a scene: where (file, field), what value, why."""

    file: str
    field: str
    value: object
    message: str

    def __str__(self) -> str:
        value = self.value
        text = _SHORT.repr(value) if not isinstance(value, str) else value
        if len(text) > 120:
            text = text[:117] + "..."
        return f"{self.file}: {self.field} = {text}: {self.message}"


class SceneError(InputError):
    """A scene that cannot be used; ``problems`` lists every reason."""

    def __init__(self, problems: Iterable[Problem]):
        self.problems = list(problems)
        super().__init__("\n".join(str(p) for p in self.problems))


@dataclass(frozen=True)
class Camera:
    """A calibrated camera ``P = K R [I | -C]`` (thesis eq. (2.10)) and its image."""

    id: str
    image: str  # path relative to the scene folder
    width: int  # pixels
    height: int  # pixels
    K: np.ndarray = field(repr=False)  # (3, 3) internal parameters
    R: np.ndarray = field(repr=False)  # (3, 3) rotation, world to camera
    C: np.ndarray = field(repr=False)  # (3,) centre, world units

    def to_json(self) -> dict:
        return {
            "id": self.id,
            "image": self.image,
            "width": int(self.width),
            "height": int(self.height),
            "K": np.asarray(self.K, dtype=float).tolist(),
            "R": np.asarray(self.R, dtype=float).tolist(),
            "C": np.asarray(self.C, dtype=float).reshape(3).tolist(),
        }


@dataclass(frozen=True)
class Pair:
    """A stereo pair: either a matches file or a rectified disparity map."""

    cameras: tuple[str, str]
    matches: str | None = None  # .npz with xi, xj
    disparity: str | None = None  # .pfm or .npy in rectified coordinates of cameras[0]
    H1: np.ndarray | None = field(default=None, repr=False)  # (3, 3) original -> rectified, camera 0
    H2: np.ndarray | None = field(default=None, repr=False)  # (3, 3) original -> rectified, camera 1

    @property
    def name(self) -> str:
        return f"{self.cameras[0]}-{self.cameras[1]}"

    def to_json(self) -> dict:
        out: dict = {"cameras": list(self.cameras)}
        if self.matches is not None:
            out["matches"] = self.matches
        if self.disparity is not None:
            out["disparity"] = self.disparity
            out["rectification"] = {
                "H1": np.asarray(self.H1, dtype=float).tolist(),
                "H2": np.asarray(self.H2, dtype=float).tolist(),
            }
        return out


@dataclass(frozen=True)
class Scene:
    """A loaded, validated scene."""

    root: Path
    cameras: tuple[Camera, ...]
    pairs: tuple[Pair, ...] = ()
    main_cameras: tuple[str, ...] | None = None
    bounds: np.ndarray | None = field(default=None, repr=False)  # (2, 3) world box [min, max], optional
    extra: dict = field(default_factory=dict, repr=False)  # unknown top-level keys, kept on rewrite

    def camera(self, camera_id: str) -> Camera:
        for cam in self.cameras:
            if cam.id == camera_id:
                return cam
        raise KeyError(f"no camera {camera_id!r} in scene {self.root}")

    def camera_index(self, camera_id: str) -> int:
        for i, cam in enumerate(self.cameras):
            if cam.id == camera_id:
                return i
        raise KeyError(f"no camera {camera_id!r} in scene {self.root}")

    @property
    def camera_ids(self) -> tuple[str, ...]:
        return tuple(c.id for c in self.cameras)

    def path(self, relative: str) -> Path:
        """``root / relative``, refused (:class:`SceneError`) when it leaves the scene folder."""
        problem = path_problem(self.root, relative)
        if problem is not None:
            raise SceneError([Problem(str(self.root / relative), "(file)", relative, problem)])
        return self.root / relative

    def with_pairs(self, pairs: Iterable[Pair]) -> "Scene":
        return replace(self, pairs=tuple(pairs))

    def to_json(self) -> dict:
        out = {
            "format": FORMAT,
            "cameras": [c.to_json() for c in self.cameras],
            "pairs": [p.to_json() for p in self.pairs],
        }
        if self.main_cameras is not None:
            out["main_cameras"] = list(self.main_cameras)
        if self.bounds is not None:
            b = np.asarray(self.bounds, dtype=float)
            out["bounds"] = {"min": b[0].tolist(), "max": b[1].tolist()}
        for key, value in self.extra.items():
            out.setdefault(key, value)
        return out


# ---------------------------------------------------------------------------
# reading and validation


class _Checker:
    def __init__(self, root: Path):
        self.root = root
        self.problems: list[Problem] = []

    def add(self, file, field_, value, message):
        self.problems.append(Problem(str(file), field_, value, message))

    def relpath(self, file, field_, value) -> str | None:
        """A path inside the scene folder, or None (problem recorded)."""
        if not isinstance(value, str) or not value:
            self.add(file, field_, value, "must be a non-empty relative path string")
            return None
        problem = path_problem(self.root, value)
        if problem is not None:
            self.add(file, field_, value, problem)
            return None
        return str(PurePosixPath(value.replace("\\", "/")))

    def matrix(self, file, field_, value, shape) -> np.ndarray | None:
        try:
            arr = np.array(value, dtype=np.float64)
        except (TypeError, ValueError, OverflowError, RecursionError):
            self.add(file, field_, value, f"must be a numeric array of shape {shape}")
            return None
        if arr.shape != shape:
            self.add(file, field_, value, f"must have shape {shape}, has {arr.shape}")
            return None
        if not np.all(np.isfinite(arr)):
            self.add(file, field_, value, "contains a non-finite number")
            return None
        if np.any(np.abs(arr) > MAX_MAGNITUDE):
            self.add(file, field_, value, f"contains a number beyond +-{MAX_MAGNITUDE:g}")
            return None
        return arr


def path_problem(folder, value: str) -> str | None:
    """Why ``value`` is not a path of a file inside ``folder``, or None.

    Refused: an absolute path (also ``C:...`` and ``\\...``), a ``..``
    component, a NUL character, and a path that leaves ``folder`` once
    symbolic links are resolved (``images/cam00.png`` linked to a file
    elsewhere). ``folder`` itself may be a link.
    """
    if "\x00" in value:
        return "path holds a NUL character"
    p = PurePosixPath(value.replace("\\", "/"))
    if p.is_absolute() or value.startswith(("/", "\\")) or (len(value) > 1 and value[1] == ":"):
        return "path must be relative to the scene folder"
    if ".." in p.parts:
        return "path escapes the scene folder ('..')"
    try:
        base = Path(folder).resolve()
        real = (base / p).resolve()
    except (OSError, RuntimeError) as exc:  # a loop of links
        return f"path cannot be resolved ({exc})"
    if real != base and base not in real.parents:
        return f"path leaves the scene folder through a symbolic link (it resolves to {real})"
    return None


def is_scene_folder(path) -> bool:
    """Whether ``path`` holds a ``scene.json`` of this format: a folder depfusion may replace."""
    try:
        raw = json.loads((Path(path) / "scene.json").read_text())
    except (OSError, ValueError, RecursionError):
        return False
    return isinstance(raw, dict) and raw.get("format") == FORMAT


def _check_K(chk: _Checker, file, fld, K):
    if K is None:
        return False
    ok = True
    if abs(K[1, 0]) > 0 or abs(K[2, 0]) > 0 or abs(K[2, 1]) > 0:
        chk.add(file, fld, K.tolist(), "K must be upper-triangular")
        ok = False
    if not (K[0, 0] > 0 and K[1, 1] > 0):
        chk.add(file, fld, K.tolist(), "focal lengths K[0][0] and K[1][1] must be positive")
        ok = False
    if abs(K[2, 2] - 1.0) > 1e-9:
        chk.add(file, fld, K.tolist(), "K[2][2] must be 1")
        ok = False
    return ok


def _check_R(chk: _Checker, file, fld, R):
    if R is None:
        return False
    with np.errstate(over="ignore", invalid="ignore"):  # (huge entries: err is inf, and said so)
        err = float(np.max(np.abs(R.T @ R - np.eye(3))))
    if not err <= ROTATION_TOLERANCE:
        chk.add(file, fld, R.tolist(), f"not a rotation: |R^T R - I| = {err:.2e} > {ROTATION_TOLERANCE:g}")
        return False
    det = float(np.linalg.det(R))
    if det < 0:
        chk.add(file, fld, R.tolist(), f"not a rotation: det(R) = {det:.6f}, must be +1")
        return False
    return True


def _parse_camera(chk: _Checker, i: int, raw) -> Camera | None:
    file = "scene.json"
    where = f"cameras[{i}]"
    if not isinstance(raw, dict):
        chk.add(file, where, raw, "must be an object")
        return None
    cid = raw.get("id")
    if not isinstance(cid, str) or not cid or "/" in cid or "-" in cid:
        chk.add(file, f"{where}.id", cid, "must be a non-empty string without '/' or '-'")
        cid = None
    else:
        where = f"cameras[{i}] ({cid})"
    image = chk.relpath(file, f"{where}.image", raw.get("image"))
    dims = []
    for key in ("width", "height"):
        v = raw.get(key)
        if isinstance(v, str):
            chk.add(file, f"{where}.{key}", repr(v), "is a string; must be a positive integer (no quotes)")
            dims.append(None)
        elif isinstance(v, bool) or not isinstance(v, int) or v <= 0 or v > MAX_IMAGE_SIDE:
            chk.add(file, f"{where}.{key}", v, f"must be a positive integer of at most {MAX_IMAGE_SIDE}")
            dims.append(None)
        else:
            dims.append(v)
    K = chk.matrix(file, f"{where}.K", raw.get("K"), (3, 3))
    R = chk.matrix(file, f"{where}.R", raw.get("R"), (3, 3))
    C = chk.matrix(file, f"{where}.C", raw.get("C"), (3,))
    k_ok = _check_K(chk, file, f"{where}.K", K)
    r_ok = _check_R(chk, file, f"{where}.R", R)
    if any(v is None for v in (cid, image, dims[0], dims[1], C)) or not (k_ok and r_ok):
        return None
    return Camera(cid, image, dims[0], dims[1], K, R, C)


def _parse_pair(chk: _Checker, i: int, raw, known: set[str]) -> Pair | None:
    file = "scene.json"
    where = f"pairs[{i}]"
    if not isinstance(raw, dict):
        chk.add(file, where, raw, "must be an object")
        return None
    cams = raw.get("cameras")
    if not (isinstance(cams, list) and len(cams) == 2 and all(isinstance(c, str) for c in cams)):
        chk.add(file, f"{where}.cameras", cams, "must be a list of two camera ids")
        return None
    ok = True
    for c in cams:
        if c not in known:
            chk.add(file, f"{where}.cameras", cams, f"unknown camera {c!r}")
            ok = False
    if cams[0] == cams[1]:
        chk.add(file, f"{where}.cameras", cams, "a pair needs two different cameras")
        ok = False
    has_m, has_d = "matches" in raw, "disparity" in raw
    if has_m == has_d:
        chk.add(file, where, sorted(raw), "a pair needs exactly one of 'matches' or 'disparity'")
        return None
    if has_m:
        path = chk.relpath(file, f"{where}.matches", raw["matches"])
        if path is None or not ok:
            return None
        return Pair((cams[0], cams[1]), matches=path)
    path = chk.relpath(file, f"{where}.disparity", raw["disparity"])
    if path is not None and not path.lower().endswith((".pfm", ".npy")):
        chk.add(file, f"{where}.disparity", path, "disparity must be a .pfm or .npy file")
        path = None
    rect = raw.get("rectification")
    if not isinstance(rect, dict):
        chk.add(file, f"{where}.rectification", rect, "a disparity pair needs {'H1': 3x3, 'H2': 3x3}")
        return None
    H1 = chk.matrix(file, f"{where}.rectification.H1", rect.get("H1"), (3, 3))
    H2 = chk.matrix(file, f"{where}.rectification.H2", rect.get("H2"), (3, 3))
    for name, H in (("H1", H1), ("H2", H2)):
        if H is not None and abs(np.linalg.det(H)) < 1e-12:
            chk.add(file, f"{where}.rectification.{name}", H.tolist(), "homography is singular")
            ok = False
    if path is None or H1 is None or H2 is None or not ok:
        return None
    return Pair((cams[0], cams[1]), disparity=path, H1=H1, H2=H2)


def _check_matches_file(chk: _Checker, scene_root: Path, pair: Pair, cams: dict[str, Camera]):
    try:
        xi, xj = read_matches(scene_root, pair)
    except SceneError as exc:  # (files relative to the scene folder, as every problem here)
        chk.problems.extend(replace(p, file=pair.matches) for p in exc.problems)
        return
    for name, x, cid in (("xi", xi, pair.cameras[0]), ("xj", xj, pair.cameras[1])):
        cam = cams[cid]
        outside = (
            (x[:, 0] < -0.5) | (x[:, 1] < -0.5) | (x[:, 0] > cam.width - 0.5) | (x[:, 1] > cam.height - 0.5)
        )
        n = int(np.count_nonzero(outside))
        if n:
            first = x[np.argmax(outside)].tolist()
            chk.add(
                pair.matches,
                name,
                first,
                f"{n} match(es) outside image {cid} ({cam.width}x{cam.height}); first shown",
            )


def _check_disparity_file(chk: _Checker, scene_root: Path, pair: Pair, cams: dict[str, Camera]):
    try:
        read_pair_disparity(scene_root, pair)
    except images.ImageFileError as exc:
        chk.add(pair.disparity, "disparity", pair.disparity, str(exc).split(": ", 1)[-1])


def load_scene(root, *, check_files: bool = True) -> Scene:
    """Read and validate ``root/scene.json`` and, with ``check_files``, every file it names.

    Raises
    ------
    SceneError
        Listing every problem found, each naming file, field and value.
    """
    root = Path(root)
    raw = _read_scene_json(root)
    chk = _Checker(root)
    fmt = raw.get("format")
    if fmt != FORMAT:
        chk.add("scene.json", "format", fmt, f"unknown format version, expected {FORMAT!r}")
        raise SceneError(_prefix(root, chk.problems))
    raw_cams = raw.get("cameras")
    if not isinstance(raw_cams, list) or not raw_cams:
        chk.add("scene.json", "cameras", raw_cams, "must be a non-empty list")
        raw_cams = []
    cameras = []
    seen_ids: set[str] = set()
    for i, rc in enumerate(raw_cams):
        cam = _parse_camera(chk, i, rc)
        rid = rc.get("id") if isinstance(rc, dict) else None
        if isinstance(rid, str) and rid in seen_ids:
            chk.add("scene.json", f"cameras[{i}].id", rid, "duplicate camera id")
            continue
        if isinstance(rid, str):
            seen_ids.add(rid)
        if cam is not None:
            cameras.append(cam)
    raw_pairs = raw.get("pairs", [])
    if not isinstance(raw_pairs, list):
        chk.add("scene.json", "pairs", raw_pairs, "must be a list")
        raw_pairs = []
    pairs = []
    seen_pairs: dict[frozenset, int] = {}
    for i, rp in enumerate(raw_pairs):
        pair = _parse_pair(chk, i, rp, seen_ids)
        if pair is None:
            continue
        key = frozenset(pair.cameras)
        if key in seen_pairs:
            chk.add("scene.json", f"pairs[{i}].cameras", list(pair.cameras), f"duplicate of pairs[{seen_pairs[key]}]")
            continue
        seen_pairs[key] = i
        pairs.append(pair)
    main = raw.get("main_cameras")
    if main is not None:
        if not (isinstance(main, list) and all(isinstance(m, str) for m in main)):
            chk.add("scene.json", "main_cameras", main, "must be a list of camera ids")
            main = None
        else:
            for m in main:
                if m not in seen_ids:
                    chk.add("scene.json", "main_cameras", main, f"unknown camera {m!r}")
            main = tuple(main)
    bounds = None
    if "bounds" in raw:
        rb = raw["bounds"]
        if not isinstance(rb, dict):
            chk.add("scene.json", "bounds", rb, "must be {'min': [x, y, z], 'max': [x, y, z]}")
        else:
            lo = chk.matrix("scene.json", "bounds.min", rb.get("min"), (3,))
            hi = chk.matrix("scene.json", "bounds.max", rb.get("max"), (3,))
            if lo is not None and hi is not None:
                if np.all(lo < hi):
                    bounds = np.stack([lo, hi])
                else:
                    chk.add("scene.json", "bounds", rb, "min must be below max on every axis")
    for key in raw:
        if key not in ("format", "cameras", "pairs", "main_cameras", "bounds", "comment", "credit", "source"):
            chk.add("scene.json", key, "...", "unknown top-level field")
    if check_files:
        _check_files(chk, root, raw_cams, cameras, pairs)
    if chk.problems:
        raise SceneError(_prefix(root, chk.problems))
    extra = {k: raw[k] for k in ("comment", "credit", "source") if k in raw}
    return Scene(root, tuple(cameras), tuple(pairs), main, bounds, extra)


def _read_scene_json(root: Path):
    """The parsed ``scene.json`` of ``root``: a JSON object, else a SceneError naming the file."""
    file = root / "scene.json"
    if not file.is_file():
        raise SceneError([Problem(str(file), "(file)", str(file), "scene.json is missing")])
    problem = path_problem(root, "scene.json")
    if problem is not None:
        raise SceneError([Problem(str(file), "(file)", str(file), problem)])
    if file.stat().st_size > MAX_SCENE_JSON_BYTES:
        raise SceneError([Problem(str(file), "(file)", f"{file.stat().st_size} bytes",
                                  f"larger than {MAX_SCENE_JSON_BYTES} bytes; not a scene description")])
    try:
        raw = json.loads(file.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise SceneError([Problem(str(file), "(file)", str(file), f"not valid JSON: {exc}")]) from None
    except RecursionError:
        raise SceneError([Problem(str(file), "(file)", str(file), "not valid JSON: nested too deeply")]) from None
    if not isinstance(raw, dict):
        raise SceneError([Problem(str(file), "(top level)", type(raw).__name__, "must be a JSON object")])
    return raw


def _check_files(chk: _Checker, root: Path, raw_cams, cameras, pairs) -> None:
    """Check every image (decoded once, its size against the camera's) and pair file."""
    by_id = {c.id: c for c in cameras}
    index = {rc.get("id"): i for i, rc in enumerate(raw_cams) if isinstance(rc, dict) and isinstance(rc.get("id"), str)}
    for cam in cameras:
        where = f"cameras[{index[cam.id]}] ({cam.id})"
        problem, _ = images.inspect_image(root / cam.image, size=(cam.width, cam.height))
        if problem is not None and problem.startswith("image is "):
            chk.add(cam.image, f"{where}.width/height", f"{cam.width}x{cam.height}", problem)
        elif problem is not None:
            chk.add(cam.image, f"{where}.image", cam.image, problem)
    for pair in pairs:
            if any(c not in by_id for c in pair.cameras):
                continue
            if pair.matches is not None:
                _check_matches_file(chk, root, pair, by_id)
            else:
                _check_disparity_file(chk, root, pair, by_id)


def _prefix(root: Path, problems: list[Problem]) -> list[Problem]:
    """Make every problem's file a path a user can open."""
    out = []
    for p in problems:
        f = Path(p.file)
        out.append(replace(p, file=str(f if f.is_absolute() else root / f)))
    return out


def read_matches(root, pair: Pair) -> tuple[np.ndarray, np.ndarray]:
    """Load a pair's matches ``(xi, xj)``, each ``(N, 2) float32``, checked.

    Raises :class:`SceneError` naming the file and field on a bad file.
    """
    root = Path(root)
    rel = pair.matches
    path = root / rel
    problem = path_problem(root, rel)
    if problem is not None:
        raise SceneError([Problem(str(path), "(file)", rel, problem)])
    if not path.is_file():
        raise SceneError([Problem(str(path), "(file)", rel, "matches file is missing")])
    try:
        data = load_npz(path, kinds="fiu")
    except ArrayFileError as exc:
        raise SceneError([Problem(str(path), "(file)", rel, f"not a readable .npz without pickles: {exc}")]) from None
    problems = []
    for key in ("xi", "xj"):
        if key not in data:
            problems.append(Problem(str(path), key, sorted(data), f"array {key!r} is missing"))
    if problems:
        raise SceneError(problems)
    xi, xj = data["xi"], data["xj"]
    for key, x in (("xi", xi), ("xj", xj)):
        if x.ndim != 2 or x.shape[1:] != (2,):
            problems.append(Problem(str(path), key, f"shape {x.shape}", "must have shape (N, 2)"))
        if x.dtype != np.float32:
            problems.append(Problem(str(path), key, f"dtype {x.dtype}", "must be float32"))
        elif not np.all(np.isfinite(x)):
            problems.append(Problem(str(path), key, "non-finite", f"{int(np.count_nonzero(~np.isfinite(x)))} non-finite value(s)"))
    if not problems and xi.shape[0] != xj.shape[0]:
        problems.append(Problem(str(path), "xi/xj", f"{xi.shape[0]} vs {xj.shape[0]}", "xi and xj must have the same length"))
    if problems:
        raise SceneError(problems)
    return xi, xj


def read_pair_disparity(root, pair: Pair) -> np.ndarray:
    """Load a disparity pair's map (float32, rectified coordinates of camera 0)."""
    problem = path_problem(root, pair.disparity)
    if problem is not None:
        raise images.ImageFileError(f"{Path(root) / pair.disparity}: {problem}")
    return images.read_raster(Path(root) / pair.disparity)


def write_matches(root, relative: str, xi: np.ndarray, xj: np.ndarray) -> None:
    """Write a matches file ``root/relative`` (npz, xi and xj as float32), atomically."""
    import io

    xi = np.ascontiguousarray(xi, dtype=np.float32)
    xj = np.ascontiguousarray(xj, dtype=np.float32)
    if xi.shape != xj.shape or xi.ndim != 2 or xi.shape[1] != 2:
        raise ValueError(f"xi and xj must both be (N, 2), got {xi.shape} and {xj.shape}")
    buf = io.BytesIO()
    np.savez_compressed(buf, xi=xi, xj=xj)
    images.atomic_write_bytes(Path(root) / relative, buf.getvalue())


def write_scene(scene: Scene, root=None) -> Path:
    """Write ``scene.json`` for ``scene`` into ``root`` (default ``scene.root``), atomically.

    Images and pair files must already be in place.
    """
    root = Path(root if root is not None else scene.root)
    root.mkdir(parents=True, exist_ok=True)
    text = json.dumps(scene.to_json(), indent=1, allow_nan=False)
    images.atomic_write_bytes(root / "scene.json", (text + "\n").encode())
    return root
