"""tools/warp_aot_cache.py's pure parts (the compile itself needs warp-lang: a packaging
helper, run by hand): the block sizes a module is compiled at, and the packed parts that
tools/offline_install.sh unpacks from .wkc/ (checked against their sha256, unpacked as warp_cache/)."""

import hashlib
import os
import subprocess
import types

from tools import warp_aot_cache as A


def test_block_sizes_follow_the_module_kind():
    mod = lambda name: types.SimpleNamespace(name=name)  # noqa: E731
    assert A.block_dims(mod("_update_gradient_cholesky__locals__kernel_d0cf3120")) == (64,)
    assert A.block_dims(mod("_nxn_broadphase__locals__kernel_a903ee65")) == (128, 256)
    assert A.block_dims(mod("ccd_kernel_builder__locals__ccd_kernel_436b890c")) == (None,)
    assert A.block_dims(mod("mujoco.mjx.third_party.mujoco_warp._src.smooth")) == (None,)
    # a prefix names a kernel builder, not any module that starts alike
    assert A.block_dims(mod("_update_gradient_cholesky_blocked__locals__kernel_1")) == (None,)


def test_pack_splits_and_restores_as_offline_install_does(tmp_path, monkeypatch):
    cache = tmp_path / "cache"
    entry = cache / "wp_mod_abc1234"
    entry.mkdir(parents=True)
    blob = os.urandom(3000)  # incompressible: several parts at a small part size
    (entry / "wp_mod_abc1234.sm90.cubin").write_bytes(blob)
    (entry / "wp_mod_abc1234.meta").write_text("{}")
    out = tmp_path / "wkc"
    out.mkdir()
    (out / "warp_kcache.tar.xz.07").write_bytes(b"stale")  # a part of an older pack goes
    monkeypatch.setattr(A, "PART_BYTES", 1024)
    parts = A.pack(str(cache), str(out))
    assert len(parts) >= 3 and all(os.path.getsize(p) <= 1024 for p in parts)
    assert sorted(os.listdir(out)) == sorted([os.path.basename(p) for p in parts] + ["warp_kcache.sha256"])
    data = b"".join(open(p, "rb").read() for p in sorted(parts))
    assert (out / "warp_kcache.sha256").read_text().split()[0] == hashlib.sha256(data).hexdigest()
    dest = tmp_path / "tmp"
    dest.mkdir()
    subprocess.run(f"cat {out}/warp_kcache.tar.xz.* | xz -d | tar -x -C {dest}", shell=True, check=True)
    assert (dest / "warp_cache" / "wp_mod_abc1234" / "wp_mod_abc1234.sm90.cubin").read_bytes() == blob
