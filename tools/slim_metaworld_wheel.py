"""A metaworld wheel without the texture images that none of its model files names.

    python tools/slim_metaworld_wheel.py .whl/metaworld-3.1.1-py3-none-any.whl   # rewrites it in place

metaworld 3.1.1's wheel is 36.7 MB, 34.2 MB of it PNG textures, of which about 25 MB are
files that no XML under metaworld/assets refers to (by file name), so MuJoCo never loads them.
Dropping those leaves every model, mesh and used texture as shipped, so frames are the same
pixels; it makes the wheel fit beside the others in a transfer of limited size to an offline
GPU host. The wheel's RECORD loses the dropped files' lines.
"""

from __future__ import annotations

import argparse
import os
import re
import sys
import zipfile

ASSETS = "metaworld/assets/"


def unused_textures(names: list[str], read) -> list[str]:
    """The .png files under metaworld/assets whose file name no .xml there contains."""
    xml = "\n".join(read(n).decode("utf-8", "replace") for n in names if n.startswith(ASSETS) and n.endswith(".xml"))
    return [n for n in names if n.startswith(ASSETS) and n.endswith(".png") and os.path.basename(n) not in xml]


def slim(src: str, dst: str) -> tuple[int, int, int]:
    """Writes `src` without its unused textures to `dst`; returns (files dropped, bytes before, after)."""
    with zipfile.ZipFile(src) as z:
        names = z.namelist()
        if not any(n.startswith(ASSETS) for n in names):
            raise ValueError(f"{src}: no {ASSETS} in it (not a metaworld wheel?)")
        drop = set(unused_textures(names, z.read))
        tmp = dst + ".tmp"
        with zipfile.ZipFile(tmp, "w", zipfile.ZIP_DEFLATED) as out:
            for info in z.infolist():
                if info.filename in drop:
                    continue
                data = z.read(info.filename)
                if re.fullmatch(r"[^/]+\.dist-info/RECORD", info.filename):
                    lines = data.decode().splitlines(keepends=True)
                    data = "".join(line for line in lines if line.split(",", 1)[0] not in drop).encode()
                out.writestr(info, data, compress_type=zipfile.ZIP_DEFLATED)
    before = os.path.getsize(src)
    os.replace(tmp, dst)
    return len(drop), before, os.path.getsize(dst)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("wheel")
    ap.add_argument("--out", default=None, help="default: rewrite the wheel in place")
    args = ap.parse_args(argv)
    try:
        n, before, after = slim(args.wheel, args.out or args.wheel)
    except (OSError, ValueError, zipfile.BadZipFile) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"dropped {n} unused textures: {before / 1e6:.1f} MB -> {after / 1e6:.1f} MB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
