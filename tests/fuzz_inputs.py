"""A seeded mutator of depfusion's inputs, run by ``tests/test_fuzz.py`` in a memory-limited child::

    python -m tests.fuzz_inputs WORKDIR --seed 2008 --cases 600

Each case copies one small valid input (``tests/inputs.py``: a scene with a matches pair and a
disparity pair, a COLMAP text model, a COLMAP binary model, a Middlebury par file, with their
images), damages one of its files in one of many ways (structured edits of the JSON and text
formats, lying array and image headers, wrong dtypes and shapes, flipped and cut bytes,
symbolic links out of the folder, ...), runs ``depfusion validate``/``ingest``/``import`` on it
in this process and checks the outcome: exit 0, or exit 2 with every message line naming a
file of the case; no exception escapes ``main``; a refused command leaves no output behind; an
accepted import validates. One JSON object on stdout says what happened.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import logging
import random
import shutil
import struct
import sys
import time
import traceback
import zipfile
import zlib
from collections import Counter
from pathlib import Path

import numpy as np

from depfusion.service.cli import main as cli_main

from tests import inputs

NUMBERS = ["-1", "0", "1", "2", "1e400", "-1e400", "nan", "inf", "1e-320", "2147483648", "18446744073709551616",
           "9" * 30, "0.5", "-0.0", "65536", "200000"]
WORDS = ["", "abc", "PINHOLE", "SIMPLE_RADIAL", "FOV", "NOPE", "../x.png", "/etc/passwd", "sub/../../x.png",
         "a.png", "b.png", "toyR0001.png", "\u00e9", "#", "1 2 3"]
JSON_VALUES = [None, True, False, 0, -1, 1, 64, 0.5, 1e300, -1e300, 1e-300, "", "64", "cam00", "cam99", "images/cam00.png", "../x.png",
               "/etc/passwd", "C:\\x", "x" * 5000, [], {}, [[[]]], [1, 2, 3], {"a": 1}, "\x00", [[1, 0, 0]] * 3]
RAW_JSON = ["1" + "0" * 400, "1e400", "-1e400", "NaN", "Infinity", "[" * 3000 + "]" * 3000, "1e-400"]


# ---------------------------------------------------------------- byte-level damage


def damage_bytes(rng: random.Random, data: bytes) -> bytes:
    op = rng.randrange(6)
    if op == 0 or not data:
        return b""
    if op == 1:
        return data[: rng.randrange(len(data))]
    if op == 2:
        out = bytearray(data)
        for _ in range(rng.randint(1, 8)):
            out[rng.randrange(len(out))] = rng.randrange(256)
        return bytes(out)
    if op == 3:
        return data + bytes(rng.randrange(256) for _ in range(rng.randint(1, 64)))
    if op == 4:
        return bytes(rng.randrange(256) for _ in range(rng.randint(1, 512)))
    cut = rng.randrange(len(data))
    return data[:cut] + bytes(rng.randrange(256) for _ in range(rng.randint(1, 16))) + data[cut:]


def link_outside(rng: random.Random, path: Path, case: Path) -> str:
    outside = case.parent / f"{case.name}-outside{path.suffix}"
    outside.write_bytes(path.read_bytes())
    path.unlink()
    path.symlink_to(outside)
    return "symbolic link out of the folder"


# ---------------------------------------------------------------- scene.json


def _json_paths(node, prefix=()):
    yield prefix
    if isinstance(node, dict):
        for k in node:
            yield from _json_paths(node[k], prefix + (k,))
    elif isinstance(node, list):
        for i, v in enumerate(node):
            yield from _json_paths(v, prefix + (i,))


def mutate_scene_json(rng: random.Random, case: Path) -> tuple[Path, str]:
    path = case / "scene.json"
    text = path.read_text()
    if rng.random() < 0.2:
        path.write_bytes(damage_bytes(rng, text.encode()))
        return path, "bytes"
    raw = json.loads(text)
    where = rng.choice(list(_json_paths(raw)))
    op = rng.randrange(4)
    marker = None
    if op == 0 and where:  # delete
        parent = raw
        for k in where[:-1]:
            parent = parent[k]
        del parent[where[-1]]
    else:
        value = rng.choice(JSON_VALUES)
        if op == 1:
            marker, value = "@@RAW@@", "@@RAW@@"
        if not where:
            raw = value
        else:
            parent = raw
            for k in where[:-1]:
                parent = parent[k]
            if op == 3 and isinstance(parent, list):
                parent.insert(where[-1], value)
            else:
                parent[where[-1]] = value
    text = json.dumps(raw)
    if marker:
        text = text.replace(f'"{marker}"', rng.choice(RAW_JSON))
    path.write_text(text)
    return path, f"json {op} at {list(where)[:4]}"


# ---------------------------------------------------------------- arrays


def _npy_lying(rng: random.Random) -> bytes:
    shape = rng.choice([(1 << 40, 2), (1 << 31, 2), (3, 1 << 60), (-1, 2), (48, 64)])
    buf = io.BytesIO()
    header = {"descr": rng.choice(["<f4", "<f8", "<U3", "|O", "<f4,<f4", "|b1"]), "fortran_order": False, "shape": shape}
    try:
        np.lib.format.write_array_header_1_0(buf, header)
    except ValueError:
        buf.write(b"\x93NUMPY\x01\x00" + struct.pack("<H", 16) + b"{'descr': 'x'}\n ")
    return buf.getvalue() + bytes(rng.randrange(256) for _ in range(rng.randint(0, 64)))


def _array(rng: random.Random, n: int, width: int) -> np.ndarray:
    shape = rng.choice([(n, width), (n, width + 1), (n,), (0, width), (n, width, 1), (width, n)])
    dtype = rng.choice([np.float32, np.float64, np.int32, np.uint8, bool, "<U2"])
    a = np.random.default_rng(rng.randrange(1 << 30)).uniform(-10, 80, shape)
    if rng.random() < 0.3 and a.size:
        a.flat[rng.randrange(a.size)] = rng.choice([np.nan, np.inf, -np.inf, 1e30])
    with np.errstate(invalid="ignore"):
        return a.astype(dtype) if dtype != "<U2" else a.astype(str).astype("<U2")


def mutate_pair(rng: random.Random, case: Path) -> tuple[Path, str]:
    path = case / "pairs" / "cam00-cam01.npz"
    op = rng.randrange(5)
    if op == 0:
        path.write_bytes(damage_bytes(rng, path.read_bytes()))
        return path, "bytes"
    if op == 1:
        return path, link_outside(rng, path, case)
    if op == 2:
        with zipfile.ZipFile(path, "w") as zf:
            zf.writestr("xi.npy", _npy_lying(rng))
            zf.writestr("xj.npy", _npy_lying(rng))
        return path, "lying header"
    arrays = {"xi": _array(rng, 200, 2), "xj": _array(rng, 200, 2)}
    if rng.random() < 0.2:
        del arrays[rng.choice(["xi", "xj"])]
    np.savez(path, **arrays)
    return path, "arrays"


def mutate_disparity(rng: random.Random, case: Path) -> tuple[Path, str]:
    path = case / "pairs" / "cam00-cam02.npy"
    op = rng.randrange(4)
    if op == 0:
        path.write_bytes(damage_bytes(rng, path.read_bytes()))
    elif op == 1:
        path.write_bytes(_npy_lying(rng))
    elif op == 2:
        np.save(path, _array(rng, 48, 64))
    else:
        return path, link_outside(rng, path, case)
    return path, f"disparity {op}"


# ---------------------------------------------------------------- images


def _png_chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))


def mutate_image_bytes(rng: random.Random, path: Path, case: Path) -> str:
    data = path.read_bytes()
    op = rng.randrange(7)
    if op == 0:
        path.write_bytes(damage_bytes(rng, data))
    elif op == 1:  # another size in the header, its CRC right or wrong
        w, h = rng.choice([(100000, 100000), (16000, 16000), (65, 48), (0, 48), (1 << 31, 1)])
        ihdr = struct.pack(">II", w, h) + data[24:29]
        chunk = _png_chunk(b"IHDR", ihdr)
        if rng.random() < 0.5:
            chunk = chunk[:-4] + b"\0\0\0\0"
        path.write_bytes(data[:8] + chunk + data[33:])
    elif op == 2:  # a valid image of another kind or size
        rgb = np.random.default_rng(rng.randrange(1 << 30)).integers(0, 256, (rng.choice([48, 24]), 64, 3), np.uint8)
        ext = rng.choice([".png", ".jpg", ".bmp"])
        ok, buf = __import__("cv2").imencode(ext, rgb)
        path.write_bytes(buf.tobytes())
    elif op == 3:  # a 16-bit PNG, or grey
        import cv2

        arr = np.zeros((48, 64), np.uint16 if rng.random() < 0.5 else np.uint8)
        path.write_bytes(cv2.imencode(".png", arr)[1].tobytes())
    elif op == 4:  # junk before the JPEG end marker
        import cv2

        jpg = cv2.imencode(".jpg", np.zeros((48, 64, 3), np.uint8))[1].tobytes()
        path.write_bytes(jpg[:-2] + bytes(rng.randrange(256) for _ in range(rng.randint(1, 40))) + jpg[-2:])
    elif op == 5:
        return link_outside(rng, path, case)
    else:
        path.unlink()
        path.mkdir()
    return f"image {op}"


def mutate_scene_image(rng: random.Random, case: Path) -> tuple[Path, str]:
    path = case / "images" / f"cam0{rng.randrange(3)}.png"
    return path, mutate_image_bytes(rng, path, case)


# ---------------------------------------------------------------- text formats (COLMAP, Middlebury)


def mutate_text(rng: random.Random, path: Path) -> str:
    text = path.read_text()
    if rng.random() < 0.15:
        path.write_bytes(damage_bytes(rng, text.encode()))
        return "bytes"
    lines = text.splitlines()
    op = rng.randrange(4)
    k = rng.randrange(len(lines))
    if op == 0:
        del lines[k]
    elif op == 1:
        lines.insert(k, lines[rng.randrange(len(lines))])
    else:
        for _ in range(1 if op == 2 else rng.randint(2, 6)):
            k = rng.randrange(len(lines))
            toks = lines[k].split(" ")
            toks[rng.randrange(len(toks))] = rng.choice(NUMBERS + WORDS)
            lines[k] = " ".join(toks)
    path.write_text("\n".join(lines) + "\n")
    return f"text {op}"


def mutate_colmap_text(rng: random.Random, case: Path) -> tuple[Path, str]:
    if rng.random() < 0.2:
        path = case / "imgs" / rng.choice(inputs.COLMAP_NAMES)
        return path, mutate_image_bytes(rng, path, case)
    path = case / "model" / rng.choice(["cameras.txt", "images.txt", "points3D.txt"])
    return path, mutate_text(rng, path)


def mutate_colmap_binary(rng: random.Random, case: Path) -> tuple[Path, str]:
    path = case / "model" / rng.choice(["cameras.bin", "images.bin", "points3D.bin"])
    data = bytearray(path.read_bytes())
    op = rng.randrange(4)
    if op == 0:
        path.write_bytes(damage_bytes(rng, bytes(data)))
        return path, "bytes"
    if op == 1:  # a count or size field
        value = rng.choice([0, 1, 3, 1 << 40, (1 << 63), (1 << 64) - 1, 200000, rng.randrange(1 << 64)])
        at = rng.choice([0, 8, 16]) if path.name == "cameras.bin" else 0
        data[at : at + 8] = struct.pack("<Q", value)
    elif op == 2:  # a 4-byte field anywhere
        at = rng.randrange(max(1, len(data) - 4))
        data[at : at + 4] = struct.pack("<i", rng.choice([-1, 0, 7, 99, 1 << 30, rng.randrange(-(1 << 31), 1 << 31)]))
    else:  # a double anywhere
        at = rng.randrange(max(1, len(data) - 8))
        data[at : at + 8] = struct.pack("<d", rng.choice([float("nan"), float("inf"), 0.0, -1.0, 1e308, 1e-308]))
    path.write_bytes(bytes(data))
    return path, f"binary {op}"


def mutate_middlebury(rng: random.Random, case: Path) -> tuple[Path, str]:
    if rng.random() < 0.2:
        path = case / f"toyR000{rng.randint(1, 3)}.png"
        return path, mutate_image_bytes(rng, path, case)
    path = case / "toy_par.txt"
    return path, mutate_text(rng, path)


# ---------------------------------------------------------------- the cases


def _scene_argv(rng, case):
    if rng.random() < 0.5:
        return [["validate", str(case)]], None
    return [["ingest", str(case), "--out", str(case.parent / f"{case.name}.zarr")]], case.parent / f"{case.name}.zarr"


def _import_argv(source):
    def argv(rng, case):
        out = case.parent / f"{case.name}-scene"
        if source == "middlebury":
            return [["import", "middlebury", str(case / "toy_par.txt"), "--images", str(case), "--out", str(out)]], out
        return [["import", "colmap", str(case / "model"), "--images", str(case / "imgs"), "--out", str(out)]], out
    return argv


KINDS = {  # kind: (base input, mutator, command lines)
    "scene.json": ("scene", mutate_scene_json, _scene_argv),
    "pair": ("scene", mutate_pair, _scene_argv),
    "disparity": ("scene", mutate_disparity, _scene_argv),
    "image": ("scene", mutate_scene_image, _scene_argv),
    "colmap-text": ("colmap-text", mutate_colmap_text, _import_argv("colmap")),
    "colmap-binary": ("colmap-binary", mutate_colmap_binary, _import_argv("colmap")),
    "middlebury": ("middlebury", mutate_middlebury, _import_argv("middlebury")),
}


def build_bases(root: Path) -> dict[str, Path]:
    bases = {"scene": inputs.scene(root / "scene")}
    for encoding in ("text", "binary"):
        inputs.colmap(root / f"colmap-{encoding}", encoding)
        bases[f"colmap-{encoding}"] = root / f"colmap-{encoding}"
    bases["middlebury"] = inputs.middlebury(root / "middlebury")[1]
    return bases


def run_cli(argv) -> tuple[int | None, str, str | None]:
    """(exit code, stderr, traceback or None) of ``depfusion ARGV`` in this process."""
    err, out = io.StringIO(), io.StringIO()
    try:
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(out):
            code = cli_main(argv)
    except SystemExit as exc:  # argparse
        return exc.code, err.getvalue(), None
    except BaseException:  # noqa: BLE001 - exactly what this looks for
        return None, err.getvalue(), traceback.format_exc()
    return code, err.getvalue(), None


def check_case(case: Path, argvs, out: Path | None) -> tuple[str | None, list]:
    """(why the commands on ``case`` did not end as they must, or None; their exit codes)."""
    codes = []
    for argv in argvs:
        code, err, tb = run_cli(argv)
        codes.append(code)
        if tb is not None:
            return f"{' '.join(argv[:2])}: traceback:\n{tb[-2500:]}", codes
        if "Warning: " in err:
            return f"{' '.join(argv[:2])}: a Python warning on stderr:\n{err[-1500:]}", codes
        if code == 2:
            lines = [ln for ln in err.splitlines()[1:] if ln.strip()]
            if not lines or not all(ln.startswith(str(case.parent)) for ln in lines):
                return f"{' '.join(argv[:2])}: exit 2 without FILE: ... lines naming the case's files:\n{err[-1500:]}", codes
            left = [p.name for p in case.parent.iterdir() if p.name.startswith((f".{case.name}-scene", f"{case.name}.zarr",
                                                                                f"{case.name}-scene"))]
            if left:
                return f"{' '.join(argv[:2])}: exit 2 left {left} behind", codes
        elif code != 0:
            return f"{' '.join(argv[:2])}: exit {code}:\n{err[-1500:]}", codes
        elif out is not None and argv[0] == "import":
            code, err, tb = run_cli(["validate", str(out)])
            if code != 0:
                return f"import accepted a scene that does not validate (exit {code}):\n{err[-1500:]}{tb or ''}", codes
    return None, codes


def run(workdir: Path, seed: int, cases: int) -> dict:
    rng = random.Random(seed)
    bases = build_bases(workdir / "base")
    names = sorted(KINDS)
    codes, kinds, failures = Counter(), Counter(), []
    t0 = time.perf_counter()
    for k in range(cases):
        kind = names[k % len(names)]
        base, mutate, command = KINDS[kind]
        case = workdir / f"case{k:04d}"
        shutil.copytree(bases[base], case, symlinks=True)
        target, how = mutate(rng, case)
        argvs, out = command(rng, case)
        why, exits = check_case(case, argvs, out)
        kinds[kind] += 1
        codes.update(f"{kind} {c}" for c in exits)
        if why is not None:
            failures.append({"case": k, "kind": kind, "file": str(target.relative_to(case)), "mutation": how,
                             "why": why})
        for p in workdir.iterdir():
            if p.name.startswith(f"case{k:04d}"):
                shutil.rmtree(p, ignore_errors=True) if p.is_dir() and not p.is_symlink() else p.unlink()
    return {"seed": seed, "cases": cases, "kinds": dict(kinds), "exit_codes": dict(sorted(codes.items())),
            "failures": failures, "seconds": round(time.perf_counter() - t0, 1)}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("workdir", type=Path)
    parser.add_argument("--seed", type=int, default=2008)
    parser.add_argument("--cases", type=int, default=600)
    args = parser.parse_args(argv)
    args.workdir.mkdir(parents=True, exist_ok=True)
    logging.getLogger("depfusion.storage.images").setLevel(logging.ERROR)  # the decoder warnings are expected here
    print(json.dumps(run(args.workdir, args.seed, args.cases)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
