"""The on-disk episode format: one ZIP file per episode, written atomically (docs/dataset.md).

A dataset is a directory:

    root/dataset.json          written once, with the first episode: format version,
                               domain, frame format and size (or null: state-only data)
    root/episodes/000000123.npz one episode (a ZIP of .npy members, so `np.load` reads it)
    root/index.jsonl           one line per episode: file name, size and metadata; a cache
                               that is checked against the directory on every open
    root/.writer.lock          held (flock) by the one live DatasetWriter, naming it (dm_jax/lockfile.py)

Why this shape: collection appends episodes for days and may crash at any time, and a
training job opens ~50k episodes and then reads six frames at a time from random
episodes. So an episode is written under a temporary name and renamed into place (a
reader sees it whole or not at all); opening reads the small index instead of 50k files
(re-reading the header of any file the index does not vouch for); and frames are stored as
one uncompressed blob with a per-frame (offset, size, crc32) table, so reading a window is
one `pread` and one JPEG decode per frame, with no need to touch the rest of the episode.
"""

from __future__ import annotations

import collections
import copy
import dataclasses
import hashlib
import io
import json
import os
import re
import struct
import threading
import zipfile
import zlib
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from dm_jax.lockfile import ExclusiveLock, LockHeld
from dm_jax.tokenize import ACTION_DIMS, HORIZONS, STATE_DIM, pad_state

FORMAT_NAME = "dualmind-episodes"
FORMAT_VERSION = 1
DOMAINS = ("metaworld", "maze")  # the loader's domain id is the index in this tuple
IMAGE_FORMATS = ("jpeg", "raw")
# Every entry of the shared 5-d action vector lies in [-1, 1] (Meta-World's own action range;
# the maze's a / 5), the range the action tokeniser covers: an episode outside it is refused.
ACTION_LIMIT = 1.0

INFO_FILE = "dataset.json"
INDEX_FILE = "index.jsonl"
LOCK_FILE = ".writer.lock"
EPISODE_DIR = "episodes"
_EPISODE_NAME = re.compile(r"^(\d{9})\.npz$")
_TEMP_MARK = ".tmp-"  # temporary names are ".<final name>.tmp-<pid>"; never matched above

# Members of an episode file. All are stored uncompressed: JPEG does not compress further,
# and stored members can be read at a known offset without going through zipfile.
_ARRAYS = ("state", "action", "reward", "success", "timestep")
_FRAME_INDEX = "frame_index.npy"  # int64 [L, 3]: (offset in frames.bin, nbytes, crc32)
_FRAMES = "frames.bin"
_PROMPT_IMAGE = "prompt_image.npy"
_META = "meta.json"
_ZIP_EPOCH = (1980, 1, 1, 0, 0, 0)  # fixed member timestamps: same episode -> same bytes


class DatasetError(ValueError):
    """A dataset on disk is missing, damaged or inconsistent; the message names the file."""


# --------------------------------------------------------------------------------------
# The in-memory episode
# --------------------------------------------------------------------------------------


@dataclasses.dataclass(eq=False)
class Episode:
    """One episode; step t pairs the observation o_t with the action a_t taken from it, and
    reward[t] / success[t] are what the environment returned for that action (docs/design.md, Data protocol).

    Arrays are coerced to the stored dtypes on construction. `state` may be narrower than
    44 (Meta-World's 39-d observation): it is zero-padded with `tokenize.pad_state`. State,
    action, reward and return must be finite, every action entry within [-1, 1]
    (ACTION_LIMIT), and every timestep a whole number in [0, the domain's horizon)
    (tokenize.HORIZONS): anything else raises ValueError naming the episode and the array.
    """

    task: str
    domain: str  # one of DOMAINS
    state: np.ndarray  # float32 [L, 44]
    action: np.ndarray  # float32 [L, 5], the shared action vector (tokenize.py)
    reward: np.ndarray  # float32 [L]
    success: np.ndarray  # bool [L]
    timestep: np.ndarray | None = None  # int32 [L]; None means 0..L-1
    frames: np.ndarray | None = None  # uint8 [L, H, W, 3] RGB, or None for state-only data
    prompt_text: str | None = None
    prompt_image: np.ndarray | None = None  # uint8 [h, w, 3] RGB (e.g. the goal image)
    seed: int = 0  # the environment seed / task variation that produced the episode
    return_: float | None = None  # None means reward.sum()
    extra: dict = dataclasses.field(default_factory=dict)  # JSON-able, free-form

    def __post_init__(self):
        if not isinstance(self.task, str) or not self.task:
            raise ValueError(f"task must be a non-empty string, got {self.task!r}")
        if self.domain not in DOMAINS:
            raise ValueError(f"domain must be one of {DOMAINS}, got {self.domain!r}")
        state = np.asarray(self.state, np.float32)
        if state.ndim != 2 or state.shape[0] < 1:
            raise ValueError(f"state must be [L, <= {STATE_DIM}] with L >= 1, got {state.shape}")
        self.state = np.ascontiguousarray(pad_state(state), np.float32)
        n = len(self.state)
        self.action = _coerce(self.action, np.float32, (n, ACTION_DIMS), "action")
        self.reward = _coerce(self.reward, np.float32, (n,), "reward")
        self.success = _coerce(np.asarray(self.success) != 0, bool, (n,), "success")
        if self.timestep is None:
            self.timestep = np.arange(n, dtype=np.int32)
        self.timestep = _timesteps(self.timestep, n, self.domain, f"episode {self.task!r} seed {self.seed}")
        if self.frames is not None:
            self.frames = _check_image(self.frames, "frames", leading=(n,))
        if self.prompt_image is not None:
            self.prompt_image = _check_image(self.prompt_image, "prompt_image", leading=())
        if self.prompt_text is not None and not isinstance(self.prompt_text, str):
            raise ValueError(f"prompt_text must be a string or None, got {self.prompt_text!r}")
        self.seed = int(self.seed)
        self.return_ = float(self.reward.sum() if self.return_ is None else self.return_)
        self.extra = dict(self.extra)
        # A NaN reaches training as action token 0 or a NaN loss far from its cause, and an
        # action outside the shared vector's range would be clipped by the tokeniser: refused here.
        for name in ("state", "action", "reward"):
            _check_finite(getattr(self, name), name, self.task, self.seed)
        if not np.isfinite(self.return_):
            raise ValueError(f"episode {self.task!r} seed {self.seed}: return is {self.return_}, not finite")
        worst = float(np.abs(self.action).max(initial=0.0))
        if worst > ACTION_LIMIT:
            raise ValueError(
                f"episode {self.task!r} seed {self.seed}: action value {worst:g} is outside the shared action "
                f"vector's range [-{ACTION_LIMIT:g}, {ACTION_LIMIT:g}] (tokenize.metaworld_action / habitat_action)"
            )

    def __len__(self) -> int:
        return len(self.state)


def _check_finite(x: np.ndarray, name: str, task: str, seed: int) -> None:
    bad = ~np.isfinite(x)
    if bad.any():
        step = int(np.argwhere(bad)[0][0])
        raise ValueError(
            f"episode {task!r} seed {seed}: {name} has {int(bad.sum())} non-finite values (first at step {step})"
        )


def _timesteps(timestep, n: int, domain: str, where: str) -> np.ndarray:
    """int32 [n] whole timesteps in [0, the domain's horizon) (tokenize.HORIZONS), checked
    before the cast so that a value past int32's range is named too."""
    raw = np.asarray(timestep)
    if raw.shape != (n,):
        raise ValueError(f"timestep must have shape {(n,)}, got {raw.shape}")
    horizon = HORIZONS[domain]
    values = raw.astype(np.float64)
    whole = np.isfinite(values) & (values == np.round(values))
    bad = np.flatnonzero(~whole | (values < 0) | (values >= horizon))
    if len(bad):
        step, value = int(bad[0]), values[bad[0]]
        if not whole[step]:
            why = f"timestep {value:g} (step {step}) is not a whole number"
        elif value < 0:
            why = f"timestep {int(value)} (step {step}) is negative"
        else:
            why = f"timestep {int(value)} (step {step}) is past the {domain} horizon of {horizon} steps"
        raise ValueError(f"{where}: {why}; timesteps lie in 0..{horizon - 1}")
    return np.ascontiguousarray(raw, np.int32)


def _coerce(x, dtype, shape, name) -> np.ndarray:
    x = np.ascontiguousarray(x, dtype)
    if x.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {x.shape}")
    return x


def _check_image(x, name, leading) -> np.ndarray:
    # uint8 only: silently scaling float images would hide a [0, 1] vs [0, 255] mistake.
    x = np.asarray(x)
    if x.dtype != np.uint8:
        raise ValueError(f"{name} must be uint8, got {x.dtype}")
    if x.ndim != len(leading) + 3 or x.shape[: len(leading)] != leading or x.shape[-1] != 3:
        raise ValueError(f"{name} must be uint8 {list(leading) + ['H', 'W', 3]}, got {x.shape}")
    return np.ascontiguousarray(x)


def _json_default(x):
    """Lets numpy scalars and arrays (a geodesic distance, a goal position) into `extra`."""
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    raise TypeError(f"{type(x).__name__} is not JSON-serialisable")


def _dumps(obj) -> str:
    return json.dumps(obj, default=_json_default, sort_keys=True, allow_nan=True)


# --------------------------------------------------------------------------------------
# Writing one episode file
# --------------------------------------------------------------------------------------


def _npy_bytes(a: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, a, allow_pickle=False)
    return buf.getvalue()


def _encode_frame(frame: np.ndarray, image_format: str, quality: int) -> bytes:
    if image_format == "raw":
        return frame.tobytes()
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(frame, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise ValueError("OpenCV failed to encode a frame as JPEG")
    return buf.tobytes()


def _episode_meta(ep: Episode, image_format: str, quality: int) -> dict:
    frames = None
    if ep.frames is not None:
        frames = {"format": image_format, "height": ep.frames.shape[1], "width": ep.frames.shape[2]}
        if image_format == "jpeg":
            frames["quality"] = quality
    return {
        "version": FORMAT_VERSION,
        "length": len(ep),
        "task": ep.task,
        "domain": ep.domain,
        "prompt_text": ep.prompt_text,
        "prompt_image": None if ep.prompt_image is None else list(ep.prompt_image.shape),
        "seed": ep.seed,
        "return": ep.return_,
        "extra": ep.extra,
        "frames": frames,
    }


def _write_episode_file(
    path: Path, ep: Episode, meta: dict, image_format: str, quality: int, fsync: bool, encoded=None
) -> None:
    def add(zf, name, data):
        zf.writestr(zipfile.ZipInfo(name, _ZIP_EPOCH), data, compress_type=zipfile.ZIP_STORED)

    with open(path, "wb") as f:
        with zipfile.ZipFile(f, "w", zipfile.ZIP_STORED) as zf:
            add(zf, _META, _dumps(meta))
            for name in _ARRAYS:
                add(zf, name + ".npy", _npy_bytes(getattr(ep, name)))
            if ep.prompt_image is not None:
                add(zf, _PROMPT_IMAGE, _npy_bytes(ep.prompt_image))
            if ep.frames is not None:
                blobs = encoded or [_encode_frame(fr, image_format, quality) for fr in ep.frames]
                sizes = np.array([len(b) for b in blobs], np.int64)
                table = np.stack(
                    [np.cumsum(sizes) - sizes, sizes, np.array([zlib.crc32(b) for b in blobs], np.int64)], axis=1
                )
                add(zf, _FRAME_INDEX, _npy_bytes(table))
                add(zf, _FRAMES, b"".join(blobs))
        f.flush()
        if fsync:
            os.fsync(f.fileno())


# --------------------------------------------------------------------------------------
# Reading: an open episode file, header validation, the dataset scan
# --------------------------------------------------------------------------------------


class _reading:
    """Turns whatever a damaged file makes zipfile / numpy / json raise into a DatasetError
    that names the file (a DatasetError raised inside passes through unchanged)."""

    def __init__(self, path):
        self.path = path

    def __enter__(self):
        return self

    def __exit__(self, typ, exc, tb):
        if exc is None or isinstance(exc, DatasetError):
            return False
        if isinstance(
            exc,
            (
                zipfile.BadZipFile,
                zlib.error,
                KeyError,
                ValueError,
                OSError,
                EOFError,
                struct.error,
                TypeError,
                AttributeError,
            ),
        ):
            raise DatasetError(
                f"{self.path}: unreadable episode file ({type(exc).__name__}: "
                f"{exc}); delete it or restore it from a copy"
            ) from exc
        return False


# numpy parses .npy headers with ast.literal_eval, which CPython 3.11 cannot run in two
# threads at once ("AST constructor recursion depth mismatch"); the loader reads with
# several threads, so header parsing is serialised (the arrays themselves are tiny). One
# lock for the process: every reader of .npy files in the loader's threads takes it
# (dm_jax/feature_cache.py too).
NPY_HEADER_LOCK = threading.Lock()


def _npy_header(zf: zipfile.ZipFile, name: str):
    """(shape, dtype) of a .npy member, reading only its header."""
    with NPY_HEADER_LOCK, zf.open(name) as f:
        version = np.lib.format.read_magic(f)
        if version == (1, 0):
            shape, _, dtype = np.lib.format.read_array_header_1_0(f)
        else:
            shape, _, dtype = np.lib.format.read_array_header_2_0(f)
    return shape, dtype


def _read_npy(zf: zipfile.ZipFile, name: str) -> np.ndarray:
    raw = zf.read(name)
    with NPY_HEADER_LOCK:
        return np.lib.format.read_array(io.BytesIO(raw), allow_pickle=False)


def _expected_shapes(meta: dict) -> dict[str, tuple[tuple, np.dtype]]:
    n = meta["length"]
    want = {
        "state.npy": ((n, STATE_DIM), np.dtype(np.float32)),
        "action.npy": ((n, ACTION_DIMS), np.dtype(np.float32)),
        "reward.npy": ((n,), np.dtype(np.float32)),
        "success.npy": ((n,), np.dtype(bool)),
        "timestep.npy": ((n,), np.dtype(np.int32)),
    }
    if meta["prompt_image"] is not None:
        want[_PROMPT_IMAGE] = (tuple(meta["prompt_image"]), np.dtype(np.uint8))
    if meta["frames"] is not None:
        want[_FRAME_INDEX] = ((n, 3), np.dtype(np.int64))
    return want


def _read_header(path: Path) -> dict:
    """Validates an episode file's structure without reading its data: the ZIP directory
    (a truncated file has none), meta.json, and the shape and dtype of every member."""
    with _reading(path), zipfile.ZipFile(path) as zf:
        meta = json.loads(zf.read(_META))
        if meta.get("version") != FORMAT_VERSION:
            raise DatasetError(
                f"{path}: episode format version {meta.get('version')!r}, this code reads {FORMAT_VERSION}"
            )
        for name, (shape, dtype) in _expected_shapes(meta).items():
            got = _npy_header(zf, name)
            if got != (shape, dtype):
                raise DatasetError(f"{path}: {name} is {got[1]} {list(got[0])}, expected {dtype} {list(shape)}")
        if meta["frames"] is not None:
            fr = meta["frames"]
            blob = zf.getinfo(_FRAMES)
            if blob.compress_type != zipfile.ZIP_STORED:
                raise DatasetError(f"{path}: {_FRAMES} must be stored uncompressed")
            raw_size = meta["length"] * fr["height"] * fr["width"] * 3
            if fr["format"] == "raw" and blob.file_size != raw_size:
                raise DatasetError(
                    f"{path}: {_FRAMES} has {blob.file_size} bytes, not "
                    f"{meta['length']} raw {fr['height']}x{fr['width']}x3 frames"
                )
        return meta


def _check_against_info(ep_dir: Path, name: str, meta: dict, info: dict) -> None:
    """An episode must agree with dataset.json on domain and frame format/size."""
    want = info["frames"]
    got = meta["frames"]
    if meta["domain"] != info["domain"]:
        raise DatasetError(f"{ep_dir / name}: domain {meta['domain']!r}, the dataset is {info['domain']!r}")
    if (want is None) != (got is None) or (
        want is not None
        and (got["format"], got["height"], got["width"]) != (want["format"], want["height"], want["width"])
    ):
        raise DatasetError(f"{ep_dir / name}: frames {got}, dataset.json says {want}")


def _read_info(root: Path) -> dict:
    path = root / INFO_FILE
    if not path.is_file():
        raise DatasetError(
            f"{path}: missing; {root} is not an episode dataset (a dataset gets its {INFO_FILE} with its first episode)"
        )
    try:
        info = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise DatasetError(f"{path}: not valid JSON ({e})") from e
    keys = set(info) if isinstance(info, dict) else set()
    missing = {"format", "version", "domain", "frames"} - keys
    if missing:
        raise DatasetError(f"{path}: not a valid {INFO_FILE} (missing {sorted(missing)})")
    if info["format"] != FORMAT_NAME or info["version"] != FORMAT_VERSION:
        raise DatasetError(
            f"{path}: format {info['format']!r} version {info['version']!r}, "
            f"this code reads {FORMAT_NAME!r} version {FORMAT_VERSION}"
        )
    return info


def _read_index(root: Path) -> dict[str, dict]:
    """file name -> index entry. The index is only a cache: a torn or garbled line (a crash
    mid-append) is skipped, and its episode is then read from its own header."""
    try:
        lines = (root / INDEX_FILE).read_bytes().splitlines()
    except FileNotFoundError:
        return {}
    try:  # one parse of the whole file is several times faster than 50k small ones
        entries = json.loads(b"[" + b",".join(x for x in lines if x.strip()) + b"]")
    except ValueError:
        entries = []
        for line in lines:
            try:
                entries.append(json.loads(line))
            except ValueError:
                continue
    return {e["file"]: e for e in entries if isinstance(e, dict) and isinstance(e.get("file"), str)}


def _scan(root: Path, info: dict | None) -> list[dict]:
    """Every episode file in root/episodes, sorted by id, as index entries
    {"file", "size", "meta"}. An index entry is trusted only while the file has the size it
    recorded (episode files are never rewritten in place, and truncation changes the size);
    any other file gets its header read and validated. Temporary files are skipped."""
    ep_dir = root / EPISODE_DIR
    index = _read_index(root)
    found = []
    try:
        it = os.scandir(ep_dir)
    except FileNotFoundError:
        return []
    with it:
        for d in it:
            if _EPISODE_NAME.match(d.name):
                found.append((d.name, d.stat().st_size))
    found.sort()
    if found and info is None:
        raise DatasetError(f"{root / INFO_FILE}: missing, but {ep_dir / found[0][0]} exists")
    entries = []
    for name, size in found:
        e = index.get(name)
        if e is None or e.get("size") != size or not isinstance(e.get("meta"), dict):
            e = {"file": name, "size": size, "meta": _read_header(ep_dir / name)}
        _check_against_info(ep_dir, name, e["meta"], info)
        entries.append(e)
    return entries


class _EpisodeFile:
    """An open episode file. Frames are read with os.pread at offsets inside the stored
    frames.bin member, so concurrent reads from several threads need no lock."""

    def __init__(self, path: Path, meta: dict):
        self.path = path
        self.meta = meta
        self._f = open(path, "rb")
        try:
            with _reading(path):
                self.zip = zipfile.ZipFile(self._f)
            self._frames_loc = None  # (frame table, start of frames.bin), found on first use
        except BaseException:
            self._f.close()
            raise

    def array(self, name: str) -> np.ndarray:
        shape, dtype = _expected_shapes(self.meta)[name]
        with _reading(self.path):
            a = _read_npy(self.zip, name)
        if a.shape != shape or a.dtype != dtype:
            raise DatasetError(f"{self.path}: {name} is {a.dtype} {list(a.shape)}, expected {dtype} {list(shape)}")
        if a.dtype.kind == "f" and not np.isfinite(a).all():  # written by other code, or damaged
            raise DatasetError(f"{self.path}: {name} holds non-finite values; delete the episode or restore it")
        return a

    def _locate_frames(self) -> tuple[np.ndarray, int]:
        # The data of a stored member starts after its local header (30 bytes + name + extra).
        with _reading(self.path):
            table = self.array(_FRAME_INDEX)
            info = self.zip.getinfo(_FRAMES)
            if info.compress_type != zipfile.ZIP_STORED:
                raise DatasetError(f"{self.path}: {_FRAMES} must be stored uncompressed")
            head = os.pread(self._f.fileno(), 30, info.header_offset)
            sig, *_, name_len, extra_len = struct.unpack("<4s5H3I2H", head)
            if sig != b"PK\x03\x04":
                raise DatasetError(f"{self.path}: bad local header for {_FRAMES}")
            start = info.header_offset + 30 + name_len + extra_len
            ends = table[:, 0] + table[:, 1]
            if len(table) and (table[:, 0].min() < 0 or ends.max() > info.file_size):
                raise DatasetError(f"{self.path}: {_FRAME_INDEX} points outside {_FRAMES}")
        return table, start

    def blob(self, s: int) -> bytes:
        """Frame s as stored (JPEG bytes, or raw pixels), checked against its CRC-32."""
        if self._frames_loc is None:  # one assignment, so a racing thread sees all or nothing
            self._frames_loc = self._locate_frames()
        table, start = self._frames_loc
        off, n, crc = (int(v) for v in table[s])
        blob = os.pread(self._f.fileno(), n, start + off)
        if len(blob) != n or zlib.crc32(blob) != crc:
            raise DatasetError(f"{self.path}: frame {s} is damaged (size or CRC mismatch)")
        return blob

    def frames(self, steps: np.ndarray) -> np.ndarray:
        fr = self.meta["frames"]
        h, w = fr["height"], fr["width"]
        out = np.empty((len(steps), h, w, 3), np.uint8)
        for j, s in enumerate(steps):
            blob = self.blob(s)
            if fr["format"] == "raw":
                out[j] = np.frombuffer(blob, np.uint8).reshape(h, w, 3)
                continue
            bgr = cv2.imdecode(np.frombuffer(blob, np.uint8), cv2.IMREAD_COLOR)
            if bgr is None or bgr.shape != (h, w, 3):
                raise DatasetError(f"{self.path}: frame {s} does not decode to {h}x{w}x3")
            cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB, dst=out[j])
        return out

    def close(self):
        self.zip.close()
        self._f.close()

    # Evicting a handle from the cache while another thread still reads from it must not
    # close it under that thread, so handles close when the last reference goes.
    def __del__(self):
        try:
            self.close()
        except Exception:  # noqa: BLE001 -- interpreter shutdown, half-built object
            pass


# The default memory for an EpisodeDataset's arrays already read (state, action, ...), per process.
ARRAY_CACHE_MB = 1024


class EpisodeDataset:
    """Read access to a dataset directory. Opening reads dataset.json, lists episodes/ and
    the index (headers only of files the index does not cover); no frame is decoded.

    Episode i is the i-th episode file in id order; with no file deleted, i is the id that
    DatasetWriter.append returned. The object pickles without its open files, so a Grain
    worker process gets its own cache of open files.

    `arrays(i)` keeps the arrays it read (read-only) while they fit in `array_cache_mb`,
    dropping the least recently used: the loader reads an episode's arrays for every window,
    and reading them from the file again (five zip members, five .npy headers) was most of a
    state-only batch's cost. A state step is ~0.2 kB, so the default holds ~5M steps.
    """

    def __init__(self, root, *, cache_size: int = 32, array_cache_mb: float = ARRAY_CACHE_MB):
        self.root = Path(root)
        self.info = _read_info(self.root)
        entries = _scan(self.root, self.info)
        self._ep_dir = self.root / EPISODE_DIR
        self._files = [e["file"] for e in entries]
        self._sizes = [int(e["size"]) for e in entries]
        self._metas = [e["meta"] for e in entries]
        self.lengths = np.array([m["length"] for m in self._metas], np.int64)
        self.tasks = sorted({m["task"] for m in self._metas})
        self.prompt_texts = sorted({m["prompt_text"] for m in self._metas} - {None})
        self.domains = sorted({m["domain"] for m in self._metas})
        self._cache_size = cache_size
        self._array_cache_bytes = int(array_cache_mb * 2**20)
        self._init_cache()

    def _init_cache(self):
        self._open: collections.OrderedDict[int, _EpisodeFile] = collections.OrderedDict()
        self._arrays: collections.OrderedDict[int, dict[str, np.ndarray]] = collections.OrderedDict()
        self._arrays_nbytes = 0
        self._lock = threading.Lock()

    def __getstate__(self):
        state = self.__dict__.copy()
        del state["_open"], state["_lock"], state["_arrays"], state["_arrays_nbytes"]
        return state

    def __setstate__(self, state):
        self.__dict__.update(state)
        self._init_cache()

    def __len__(self) -> int:
        return len(self._metas)

    def __repr__(self) -> str:
        steps = int(self.lengths.sum())
        return f"EpisodeDataset({str(self.root)!r}, {len(self)} episodes, {steps} steps)"

    @property
    def domain(self) -> str:
        return self.info["domain"]

    @property
    def has_frames(self) -> bool:
        return self.info["frames"] is not None

    @property
    def frame_size(self) -> tuple[int, int] | None:
        fr = self.info["frames"]
        return None if fr is None else (fr["height"], fr["width"])

    @property
    def image_format(self) -> str | None:
        return None if self.info["frames"] is None else self.info["frames"]["format"]

    def _check(self, i: int) -> int:
        i = int(i)
        if not 0 <= i < len(self):
            raise IndexError(f"episode {i} out of range for {len(self)} episodes")
        return i

    def path(self, i: int) -> Path:
        return self._ep_dir / self._files[self._check(i)]

    def fingerprint(self) -> str:
        """SHA-256 (hex) of the dataset's manifest: dataset.json and, per episode, its file
        name, byte size and metadata. Episode files are written once and never rewritten in
        place, so an added, removed, replaced or truncated episode changes it; the frames'
        bytes themselves are not read (each frame carries its own CRC-32, checked on read)."""
        blob = _dumps({"info": self.info, "episodes": [list(x) for x in zip(self._files, self._sizes, self._metas)]})
        return hashlib.sha256(blob.encode()).hexdigest()

    def column(self, key: str) -> list:
        """One metadata field for every episode, e.g. column("task"), without copying."""
        return [m[key] for m in self._metas]

    def meta(self, i: int) -> dict[str, Any]:
        """task, domain, prompt_text, seed, return, extra, length, plus `prompt_image` (its
        shape or None), `frames` (format and size or None) and `file`."""
        i = self._check(i)
        m = copy.deepcopy(self._metas[i])
        m.pop("version", None)
        m["file"] = self._files[i]
        return m

    def _file(self, i: int) -> _EpisodeFile:
        i = self._check(i)
        with self._lock:
            f = self._open.get(i)
            if f is not None:
                self._open.move_to_end(i)
                return f
        f = _EpisodeFile(self.path(i), self._metas[i])
        with self._lock:
            self._open[i] = f
            while len(self._open) > self._cache_size:
                self._open.popitem(last=False)
        return f

    def arrays(self, i: int) -> dict[str, np.ndarray]:
        """state, action, reward, success, timestep of episode i (no frames), read-only."""
        i = self._check(i)
        with self._lock:
            if (hit := self._arrays.get(i)) is not None:
                self._arrays.move_to_end(i)
                return hit
        f = self._file(i)
        out = {name: f.array(name + ".npy") for name in _ARRAYS}
        for a in out.values():
            a.setflags(write=False)
        size = sum(a.nbytes for a in out.values())
        with self._lock:
            if i not in self._arrays and size <= self._array_cache_bytes:
                self._arrays[i] = out
                self._arrays_nbytes += size
                while self._arrays_nbytes > self._array_cache_bytes:
                    _, old = self._arrays.popitem(last=False)
                    self._arrays_nbytes -= sum(a.nbytes for a in old.values())
        return out

    def prompt_image(self, i: int) -> np.ndarray | None:
        f = self._file(i)
        return None if f.meta["prompt_image"] is None else f.array(_PROMPT_IMAGE)

    def frames(self, i: int, steps: Iterable[int]) -> np.ndarray:
        """uint8 [n, H, W, 3] RGB frames of the requested steps (any order, repeats allowed);
        only those frames are read and decoded."""
        f = self._file(i)
        steps = np.asarray(list(steps) if not isinstance(steps, np.ndarray) else steps, np.int64)
        steps = steps.reshape(-1)
        if f.meta["frames"] is None:
            raise ValueError(f"{f.path}: the dataset has no frames (state-only)")
        n = f.meta["length"]
        if len(steps) and (steps.min() < 0 or steps.max() >= n):
            raise IndexError(f"steps {steps.tolist()} out of range for an episode of {n} steps")
        return f.frames(steps)

    def frame_bytes(self, i: int) -> list[bytes]:
        """Every frame of episode i as stored (JPEG bytes in a "jpeg" dataset, raw pixels in a
        "raw" one), CRC-checked and not decoded: what an export passes on unchanged."""
        f = self._file(i)
        if f.meta["frames"] is None:
            raise ValueError(f"{f.path}: the dataset has no frames (state-only)")
        with _reading(f.path):
            return [f.blob(s) for s in range(f.meta["length"])]

    def episode(self, i: int, *, frames: bool = True) -> Episode:
        i = self._check(i)
        m = self._metas[i]
        arrays = {k: a.copy() for k, a in self.arrays(i).items()}  # the caller's to change
        with_frames = frames and m["frames"] is not None
        return Episode(
            task=m["task"],
            domain=m["domain"],
            **arrays,
            frames=self.frames(i, range(m["length"])) if with_frames else None,
            prompt_text=m["prompt_text"],
            prompt_image=self.prompt_image(i),
            seed=m["seed"],
            return_=m["return"],
            extra=copy.deepcopy(m["extra"]),
        )


# --------------------------------------------------------------------------------------
# The writer
# --------------------------------------------------------------------------------------


def _atomic_write_text(path: Path, text: str, fsync: bool) -> None:
    tmp = path.with_name(f".{path.name}{_TEMP_MARK}{os.getpid()}")
    with open(tmp, "w") as f:
        f.write(text)
        f.flush()
        if fsync:
            os.fsync(f.fileno())
    os.replace(tmp, path)


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _check_encoded(encoded, ep: Episode, image_format: str) -> list[bytes]:
    """Encoded frames for `ep`, as bytes, each one decoding to its frames' size."""
    if image_format != "jpeg" or ep.frames is None:
        raise ValueError("encoded_frames needs a jpeg dataset and an episode with frames")
    blobs = [bytes(b) for b in encoded]
    if len(blobs) != len(ep):
        raise ValueError(f"episode {ep.task!r} seed {ep.seed}: {len(blobs)} encoded frames for {len(ep)} steps")
    for s, blob in enumerate(blobs):
        img = cv2.imdecode(np.frombuffer(blob, np.uint8), cv2.IMREAD_COLOR)
        if img is None or img.shape != ep.frames.shape[1:]:
            raise ValueError(
                f"episode {ep.task!r} seed {ep.seed}: encoded frame {s} does not decode to "
                f"{'x'.join(map(str, ep.frames.shape[1:]))}"
            )
    return blobs


class DatasetWriter:
    """Appends episodes to a dataset directory, creating it if needed, resuming it if not.

    Each episode goes to a temporary file in episodes/, is fsync'ed, then renamed to its
    final name with os.replace, so a crash leaves either the whole episode or a temporary
    file that readers ignore and the next writer deletes. Opening an existing dataset
    validates every episode (raising DatasetError on a damaged one), removes leftovers and
    rewrites the index so it matches the directory. One writer per dataset at a time (an
    flock on .writer.lock enforces it, dm_jax.lockfile; a crashed writer's lock dies with its process).
    """

    def __init__(self, root, image_format: str = "jpeg", jpeg_quality: int = 95, *, fsync: bool = True):
        if image_format not in IMAGE_FORMATS:
            raise ValueError(f"image_format must be one of {IMAGE_FORMATS}, got {image_format!r}")
        if not 1 <= int(jpeg_quality) <= 100:
            raise ValueError(f"jpeg_quality must be in 1..100, got {jpeg_quality}")
        self.root = Path(root)
        self.image_format = image_format
        self.jpeg_quality = int(jpeg_quality)
        self._fsync = fsync
        self._ep_dir = self.root / EPISODE_DIR
        self._ep_dir.mkdir(parents=True, exist_ok=True)

        try:
            self._lock = ExclusiveLock(self.root / LOCK_FILE)
        except LockHeld as e:
            raise DatasetError(f"{e.path}: another DatasetWriter has this dataset open ({e.holder})") from None
        try:
            self._open_existing()
        except BaseException:
            self.close()
            raise

    def _open_existing(self):
        # With the lock held no other writer is live, so any temporary file is a leftover.
        for d in (self.root, self._ep_dir):
            for p in d.iterdir():
                if p.name.startswith(".") and _TEMP_MARK in p.name:
                    p.unlink()
        self.info = _read_info(self.root) if (self.root / INFO_FILE).exists() else None
        if (
            self.info is not None
            and self.info["frames"] is not None
            and self.info["frames"]["format"] != self.image_format
        ):
            raise ValueError(
                f"{self.root} stores frames as {self.info['frames']['format']!r}; "
                f"open its writer with image_format={self.info['frames']['format']!r}"
            )
        entries = _scan(self.root, self.info)
        _atomic_write_text(self.root / INDEX_FILE, "".join(_dumps(e) + "\n" for e in entries), self._fsync)
        self._counts = collections.Counter(e["meta"]["task"] for e in entries)
        self._num = len(entries)
        ids = [int(_EPISODE_NAME.match(e["file"]).group(1)) for e in entries]
        self._next_id = max(ids) + 1 if ids else 0

    @property
    def num_episodes(self) -> int:
        return self._num

    def count_by_task(self) -> dict[str, int]:
        """Episodes per task already on disk: what a resumed collection still has to do."""
        return dict(sorted(self._counts.items()))

    def _ensure_info(self, ep: Episode) -> None:
        frames = None
        if ep.frames is not None:
            frames = {"format": self.image_format, "height": ep.frames.shape[1], "width": ep.frames.shape[2]}
        if self.info is None:
            self.info = {"format": FORMAT_NAME, "version": FORMAT_VERSION, "domain": ep.domain, "frames": frames}
            _atomic_write_text(self.root / INFO_FILE, json.dumps(self.info, indent=2) + "\n", self._fsync)
            return
        want = self.info["frames"]
        if ep.domain != self.info["domain"]:
            raise ValueError(f"episode domain {ep.domain!r}; {self.root} is a {self.info['domain']!r} dataset")
        if (want is None) != (frames is None) or (
            want is not None and frames != {k: want[k] for k in ("format", "height", "width")}
        ):
            raise ValueError(f"episode frames {frames}; {self.root} stores {want}")

    def append(self, episode: Episode, *, encoded_frames: list[bytes] | None = None) -> int:
        """Writes one episode; returns its id (the number in its file name). `encoded_frames`
        (a "jpeg" dataset): the frames' JPEG bytes, stored unchanged instead of encoding
        `episode.frames` again (an import passing another dataset's bytes through); each must
        decode to a frame of `episode.frames`' size."""
        if not self._lock.held:
            raise ValueError("append on a closed DatasetWriter")
        # A copy through __init__ re-validates fields reassigned after construction.
        episode = dataclasses.replace(episode)
        if encoded_frames is not None:
            encoded_frames = _check_encoded(encoded_frames, episode, self.image_format)
        meta = _episode_meta(episode, self.image_format, self.jpeg_quality)
        try:
            line_meta = json.loads(_dumps(meta))  # fails here, not half-way through a file
        except TypeError as e:
            raise ValueError(f"episode extra is not JSON-serialisable: {e}") from e
        self._ensure_info(episode)
        eid = self._next_id
        name = f"{eid:09d}.npz"
        final = self._ep_dir / name
        tmp = self._ep_dir / f".{name}{_TEMP_MARK}{os.getpid()}"
        try:
            _write_episode_file(tmp, episode, meta, self.image_format, self.jpeg_quality, self._fsync, encoded_frames)
            os.replace(tmp, final)
        except OSError as e:  # a full disk: the partial file goes (finally), the dataset is as it was
            raise OSError(e.errno, e.strerror, str(final)) from e
        finally:
            if tmp.exists():
                tmp.unlink()
        if self._fsync:
            _fsync_dir(self._ep_dir)
        self._next_id += 1
        self._num += 1
        self._counts[episode.task] += 1
        # The episode is durable now; the index line is only a cache (a crash before it
        # lands, or a torn line, costs the next open one header read).
        try:
            with open(self.root / INDEX_FILE, "a") as f:
                f.write(_dumps({"file": name, "size": final.stat().st_size, "meta": line_meta}) + "\n")
        except OSError as e:
            raise OSError(e.errno, e.strerror, str(self.root / INDEX_FILE)) from e
        return eid

    def close(self) -> None:
        self._lock.release()

    def __enter__(self) -> DatasetWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def dataset_domain(path) -> str | None:
    """The domain recorded in a dataset directory's dataset.json; None if there is no readable one."""
    try:
        return _read_info(Path(path))["domain"]
    except DatasetError:
        return None


# --- which renderer drew a dataset's frames -------------------------------------------------
# Meta-World frames come from MuJoCo's OpenGL renderer or MuJoCo Warp's ray caster, whose
# pixels differ (envs/metaworld/render_warp.py); the collector writes the one it used here, a
# training run records its datasets' renderers in the checkpoint, and eval.metaworld refuses
# to show an image model frames from the other one.
RENDERER_FILE = "renderer.json"


def dataset_renderer(path) -> str | None:
    """The renderer ('opengl' | 'warp') recorded in a dataset directory, None if none is (state-only
    data, the maze domain, or a dataset collected before renderers were recorded)."""
    f = Path(path) / RENDERER_FILE
    if not f.exists():
        return None
    try:
        with open(f) as fh:
            return json.load(fh)["renderer"]
    except (OSError, ValueError, KeyError) as e:
        raise DatasetError(f"{f}: unreadable renderer record ({e})") from e


# --- what a dataset's state vector carries ---------------------------------------------------
# The maze's state vector is zero (ImageNav has none) unless its episodes were collected with
# the pointgoal control (envs.maze.collect --pointgoal), which adds the goal's distance and
# bearing. A training run records it in the checkpoint, and eval.habitat builds its env to match.


def dataset_state_sensors(ds: EpisodeDataset) -> tuple[str, ...]:
    """The sensors in a dataset's state vectors beyond its domain's own: ("pointgoal",) for
    maze episodes collected with the pointgoal control, () otherwise."""
    return ("pointgoal",) if any(e.get("pointgoal") for e in ds.column("extra")) else ()
