"""MuJoCo Warp's CUDA kernels compiled ahead of time on a CPU, packed for a GPU host (a packaging
helper, not a test): a fresh GPU host compiles them for ~4 minutes before its first Warp step (on
an H100: ~25 s for each of five CCD kernel variants alone), and this cache lets it load them instead.

Warp builds a module's kernels from Python source when a WarpEnv or WarpRenderer first
uses them, and names its cache entry by a hash of that source and the module's options.
On a CPU the same tasks create the same modules with the same hashes as on the card
(checked against an H100's log: `_efc_contact_init` 50939fb, `_qfrc_smooth` 8b82398,
`_solve_done` a390241), and Warp's NVRTC compiles CUDA without a GPU. So this script

  1. builds a WarpEnv (and a WarpRenderer) for every task and runs a reset, a step and a
     frame on the CPU, which creates the modules the card will ask for;
  2. compiles each module for sm_`--arch` (90: the H100 and H200) into the layout of
     Warp's kernel cache (`wp_<module>_<hash>/<same>.sm90.cubin` and `.meta`; the CUDA
     sources are dropped);
  3. packs that as `warp_cache/` in `warp_kcache.tar.xz.NN` parts of 15 MiB and a sha256,
     which tools/offline_install.sh unpacks from `.wkc/` into the host's WARP_CACHE_PATH.

`--pack DIR` skips 1 and 2 and packs an existing kernel cache instead (a GPU host's own
WARP_CACHE_PATH, to carry what the card compiled to the next fresh host).

Not covered: kernels MuJoCo Warp builds only for CUDA devices (a few tiled solver
variants, which the CPU never creates) and modules whose kernels are all generic; the card
compiles those itself. A cubin the card's driver refuses is compiled again there.

    .venv-warp/bin/python tools/warp_aot_cache.py --out .wkc          # all 50 tasks, ~25 min on 2 cores
    .venv-warp/bin/python tools/warp_aot_cache.py --tasks reach-v3 --out /tmp/wkc
    python3 tools/warp_aot_cache.py --pack /tmp/warp_cache --out wkc  # on the GPU host
"""

from __future__ import annotations

import argparse
import hashlib
import os
import shutil
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

PART_BYTES = 15 * 2**20  # each part fits a transfer limited to 16 MiB a file


def create_modules(names, log=print) -> None:
    """Reset, step and render one batch of two envs of each task on the CPU."""
    import numpy as np

    from envs.metaworld.render_warp import WarpRenderer
    from envs.metaworld.variations import eval_variations
    from envs.metaworld.warp_backend import WarpEnv

    for name in names:
        t = time.perf_counter()
        env = WarpEnv(name, 2)
        state = env.step(env.reset(eval_variations(name, [0, 1])), np.zeros((2, 4), np.float32))
        renderer = WarpRenderer(env)  # alive until its frames are read: the FFI call finds it by id
        frames, state = renderer.render(state)
        np.asarray(frames)
        del renderer
        log(f"{name}: modules created in {time.perf_counter() - t:.1f} s")


# A module's cache entry is named by a hash that includes the block size it is launched
# with. Most of MuJoCo Warp's modules run at Warp's default (256) or carry their own (the
# CCD kernels: 64); these are launched with others (mujoco_warp's BlockDim defaults). Read
# off an H100's compile log by matching every logged module's hash against the hashes
# of block sizes 1..1024 here; each of these matched exactly one (nxn_broadphase: two).
BLOCK_DIMS = {
    "_efc_contact_jac_dense": (32,),
    "_linesearch_iterative_kernel": (32,),
    "_nxn_broadphase": (128, 256),
    "_small_cholesky_factorize_solve_block": (64,),
    "_tile_cholesky_factorize_solve_block": (32,),
    "_update_gradient_JTDAJ_dense_tiled": (128,),
    "_update_gradient_cholesky": (64,),
}


def block_dims(module) -> tuple:
    """The block sizes (None: the module's own) the card loads this module with."""
    for prefix, dims in BLOCK_DIMS.items():
        if module.name.startswith(prefix + "__locals__"):
            return dims
    return (None,)


def compile_modules(cache_dir: str, arch: int, threads: int, log=print) -> dict:
    """Every Warp module created so far, compiled for sm_arch into cache_dir's layout, at
    each block size the card launches it with."""
    import warp as wp
    import warp._src.context as wpc

    modules = list(wpc.user_modules.values())
    done, refused = [], []

    def one(module):
        out = []
        for bd in block_dims(module):
            ident = module.get_module_identifier(block_dim=bd)
            saved = module.options["block_dim"]
            try:
                if bd is not None:
                    module.options["block_dim"] = bd
                wp.compile_aot_module(module, arch=arch, module_dir=os.path.join(cache_dir, ident))
                out.append((ident, None))
            except Exception as e:  # noqa: BLE001  generic-only modules and the like: the card compiles them
                out.append((ident, f"{type(e).__name__}: {str(e).splitlines()[0][:120]}"))
            finally:
                module.options["block_dim"] = saved
        return out

    t = time.perf_counter()
    with ThreadPoolExecutor(max(1, threads)) as pool:
        for results in pool.map(one, modules):
            for ident, err in results:
                (refused if err else done).append((ident, err))
                if err:
                    log(f"  not compiled: {ident}: {err}")
    for root, _, files in os.walk(cache_dir):  # only the cubin and the meta are read on the card
        for f in files:
            if not (f.endswith(".cubin") or f.endswith(".ptx") or f.endswith(".meta")):
                os.remove(os.path.join(root, f))
    log(
        f"{len(done)} of {len(done) + len(refused)} module variants ({len(modules)} modules) compiled for "
        f"sm_{arch} in {time.perf_counter() - t:.0f} s"
    )
    return dict(compiled=len(done), refused=[i for i, _ in refused], modules=len(modules))


def pack(cache_dir: str, out: str) -> list[str]:
    """cache_dir as warp_cache/ in an xz'd tar, split into PART_BYTES parts, plus its sha256,
    written to out/ atomically (parts first, the sha256 last: tools/offline_install.sh checks it)."""
    os.makedirs(out, exist_ok=True)
    for f in os.listdir(out):
        if f.startswith("warp_kcache."):
            os.remove(os.path.join(out, f))
    with tempfile.TemporaryDirectory() as tmp:
        root = os.path.join(tmp, "warp_cache")
        shutil.copytree(cache_dir, root)
        tar = os.path.join(tmp, "warp_kcache.tar.xz")
        subprocess.run(["tar", "-C", tmp, "-cJf", tar, "warp_cache"], check=True, env=dict(os.environ, XZ_OPT="-6 -T0"))
        data = open(tar, "rb").read()
    parts = []
    for k in range(0, max(len(data), 1), PART_BYTES):
        path = os.path.join(out, f"warp_kcache.tar.xz.{k // PART_BYTES:02d}")
        with open(path + ".tmp", "wb") as f:
            f.write(data[k : k + PART_BYTES])
        os.replace(path + ".tmp", path)
        parts.append(path)
    with open(os.path.join(out, "warp_kcache.sha256.tmp"), "w") as f:
        f.write(hashlib.sha256(data).hexdigest() + "\n")
    os.replace(os.path.join(out, "warp_kcache.sha256.tmp"), os.path.join(out, "warp_kcache.sha256"))
    return parts


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(
        prog="python tools/warp_aot_cache.py",
        description=__doc__.split("\n\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="example: .venv-warp/bin/python tools/warp_aot_cache.py --tasks MT50 --arch 90 --out .wkc",
    )
    ap.add_argument("--tasks", nargs="+", default=["MT50"], help="task names or sets (default: all 50)")
    ap.add_argument("--arch", type=int, default=90, help="CUDA compute capability (90: H100 / H200)")
    ap.add_argument("--threads", type=int, default=os.cpu_count() or 1, help="modules compiled at once")
    ap.add_argument("--out", default=".wkc", help="folder for warp_kcache.tar.xz.NN and warp_kcache.sha256")
    ap.add_argument(
        "--pack",
        default=None,
        metavar="DIR",
        help="pack this existing Warp kernel cache instead of compiling one (no warp-lang needed)",
    )
    args = ap.parse_args(argv)
    if args.pack:
        if not os.path.isdir(args.pack):
            raise SystemExit(f"warp_aot_cache: --pack {args.pack}: no such folder")
        parts = pack(args.pack, args.out)
        print(f"{args.pack} -> {len(parts)} part(s), {sum(map(os.path.getsize, parts)) / 2**20:.1f} MB in {args.out}/")
        return 0

    from envs.metaworld.registry import resolve
    from envs.metaworld.warp_backend import warp_available

    why = warp_available()
    if why:
        raise SystemExit(f"warp_aot_cache: {why} (run it with .venv-warp/bin/python: make test-warp builds it)")
    names = resolve(args.tasks)
    t0 = time.perf_counter()
    create_modules(names)
    with tempfile.TemporaryDirectory() as cache:
        stats = compile_modules(cache, args.arch, args.threads)
        parts = pack(cache, args.out)
    size = sum(os.path.getsize(p) for p in parts)
    print(
        f"{stats['compiled']} modules for sm_{args.arch} ({len(names)} tasks) -> {len(parts)} part(s), "
        f"{size / 2**20:.1f} MB in {args.out}/ ({time.perf_counter() - t0:.0f} s)"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
