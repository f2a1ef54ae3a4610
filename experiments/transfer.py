"""An experiment workdir's state in parts of bounded size, for hosts that keep files only briefly.

`pack(workdir, out)` writes one uncompressed tar stream, split into `out/pack.NNN` parts of at
most `part_bytes` (default 15 MiB), and `out/pack.json` (the parts, their sizes and the
stream's SHA-256). The stream holds the stage markers (not the collection's: data are not
packed and are collected again where the pack is unpacked), every training's history.jsonl
and latest checkpoint (only its `params` and `meta` once the training has finished, which is
what Phase II initialisation and evaluation read; the optimiser state too while it has not),
and the evaluations. `unpack(parts, workdir)` checks the hash and restores the files.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import re
import tarfile

MANIFEST = "pack.json"
PART_BYTES = 15 * 2**20


class TransferError(ValueError):
    pass


def _latest_step(ckpt_dir: str) -> str | None:
    steps = [d for d in os.listdir(ckpt_dir) if re.fullmatch(r"\d+", d)] if os.path.isdir(ckpt_dir) else []
    return max(steps, key=int) if steps else None


def members(workdir: str) -> list[str]:
    """The paths (relative to `workdir`) that `pack` writes, in order."""
    out = []
    stages = os.path.join(workdir, "stages")
    finished = set()
    if os.path.isdir(stages):
        for name in sorted(os.listdir(stages)):
            if name.endswith(".json") and not name.startswith("collect."):
                out.append(f"stages/{name}")
                if name.startswith("phase"):
                    finished.add(name.split(".", 1)[1][: -len(".json")])
    train = os.path.join(workdir, "train")
    for run in sorted(os.listdir(train)) if os.path.isdir(train) else []:
        if os.path.exists(os.path.join(train, run, "history.jsonl")):
            out.append(f"train/{run}/history.jsonl")
        step = _latest_step(os.path.join(train, run, "checkpoints"))
        if step is None:
            continue
        base = os.path.join(train, run, "checkpoints", step)
        items = ("params", "meta") if run in finished else sorted(os.listdir(base))
        for item in items:
            root = os.path.join(base, item)
            if os.path.isfile(root):
                out.append(os.path.relpath(root, workdir))
            for d, _, files in sorted(os.walk(root)):
                out += [os.path.relpath(os.path.join(d, f), workdir) for f in sorted(files)]
        for f in sorted(os.listdir(base)):  # orbax's own step metadata files
            if os.path.isfile(os.path.join(base, f)) and os.path.relpath(os.path.join(base, f), workdir) not in out:
                out.append(os.path.relpath(os.path.join(base, f), workdir))
    ev = os.path.join(workdir, "eval")
    out += [f"eval/{f}" for f in sorted(os.listdir(ev))] if os.path.isdir(ev) else []
    return out


class _PartWriter(io.RawIOBase):
    def __init__(self, out: str, part_bytes: int):
        self.out, self.part_bytes = out, part_bytes
        self.parts: list[dict] = []
        self.sha = hashlib.sha256()
        self._f = None
        self._left = 0

    def writable(self):
        return True

    def write(self, b):
        b = memoryview(b)
        done = 0
        while done < len(b):
            if self._left == 0:
                self._next()
            n = min(self._left, len(b) - done)
            self._f.write(b[done : done + n])
            self.sha.update(b[done : done + n])
            self.parts[-1]["bytes"] += n
            self._left -= n
            done += n
        return done

    def _next(self):
        if self._f:
            self._f.close()
        name = f"pack.{len(self.parts):03d}"
        self._f = open(os.path.join(self.out, name), "wb")
        self.parts.append(dict(name=name, bytes=0))
        self._left = self.part_bytes

    def close(self):
        if self._f:
            self._f.close()
            self._f = None
        super().close()


def pack(workdir: str, out: str, part_bytes: int = PART_BYTES) -> list[str]:
    """Writes the parts and the manifest into `out`; returns the parts' paths."""
    if part_bytes < 1:
        raise TransferError(f"part_bytes must be >= 1, got {part_bytes}")
    if not os.path.isdir(workdir):
        raise TransferError(f"{workdir}: no such workdir")
    names = members(workdir)
    if not names:
        raise TransferError(f"{workdir} holds nothing to pack (no stage markers, runs or evaluations)")
    os.makedirs(out, exist_ok=True)
    for old in os.listdir(out):
        if re.fullmatch(r"pack\.\d{3}", old):
            os.unlink(os.path.join(out, old))
    w = _PartWriter(out, part_bytes)
    with tarfile.open(fileobj=w, mode="w|", format=tarfile.PAX_FORMAT) as tar:
        for name in names:
            tar.add(os.path.join(workdir, name), arcname=name, recursive=False)
    w.close()
    manifest = dict(parts=w.parts, sha256=w.sha.hexdigest(), files=len(names))
    with open(os.path.join(out, MANIFEST), "w") as f:
        json.dump(manifest, f, indent=1)
    return [os.path.join(out, p["name"]) for p in w.parts]


class _PartReader(io.RawIOBase):
    def __init__(self, paths):
        self.paths, self._i, self._f = list(paths), 0, None

    def readable(self):
        return True

    def readinto(self, b):
        while self._i < len(self.paths):
            if self._f is None:
                self._f = open(self.paths[self._i], "rb")
            n = self._f.readinto(b)
            if n:
                return n
            self._f.close()
            self._f, self._i = None, self._i + 1
        return 0


def unpack(src: str, workdir: str) -> list[str]:
    """Restores a pack written into `src` under `workdir`; returns the files' names."""
    path = os.path.join(src, MANIFEST)
    if not os.path.exists(path):
        raise TransferError(f"{src}: no {MANIFEST}")
    with open(path) as f:
        manifest = json.load(f)
    paths = [os.path.join(src, p["name"]) for p in manifest["parts"]]
    sha = hashlib.sha256()
    for p, rec in zip(paths, manifest["parts"]):
        if not os.path.exists(p):
            raise TransferError(f"{p}: part missing")
        if os.path.getsize(p) != rec["bytes"]:
            raise TransferError(f"{p}: {os.path.getsize(p)} bytes, the manifest says {rec['bytes']}")
        with open(p, "rb") as f:
            for chunk in iter(lambda: f.read(1 << 22), b""):
                sha.update(chunk)
    if sha.hexdigest() != manifest["sha256"]:
        raise TransferError(f"{src}: the parts' SHA-256 does not match {MANIFEST}")
    names = []
    with tarfile.open(fileobj=io.BufferedReader(_PartReader(paths)), mode="r|") as tar:
        for m in tar:
            if m.name.startswith("/") or ".." in m.name.split("/") or not (m.isfile() or m.isdir()):
                raise TransferError(f"{src}: refusing the member {m.name!r}")
            tar.extract(m, workdir, filter="data")
            names.append(m.name)
    return names
