"""Orbax checkpoints: parameters, optimiser/EMA state and a JSON record of the run.

Layout: `<workdir>/checkpoints/<step>/{params, train, meta}`. `params` alone is enough to act
(`dm_jax.agent.Agent.load` and Phase II initialisation read only it and `meta`); `train`
holds what `--resume` needs (optimiser state, EMA target encoder, PRNG key) and is absent
from a checkpoint written by `Agent.save`; `meta` is JSON: the model config, the objective,
the loader's iterator state at that step, the prompt texts, the domains of the training
data (`domains`; an evaluator refuses another domain's checkpoint, `Agent.require_domain`)
and the prompt encoder's record (names, weight/vocabulary SHA-256; checked on resume and by
evaluators). Orbax writes each
step into a temporary directory and renames it when complete, so a killed run never
leaves a half checkpoint that reads as whole.

`meta` also records a CRC-32 of every array of `params` and `train` (`checksums`), computed
from the arrays that were saved; every restore recomputes them and refuses a checkpoint whose
arrays differ (flipped bytes on disk would otherwise load as NaN or wrong weights), naming
the checkpoint and the first damaged array. Checkpoints written before the checksums existed
restore unchecked.
"""

from __future__ import annotations

import contextlib
import glob
import logging
import os
import re
import shutil
import sys
import time
import zlib
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp

from dm_jax.config import ModelConfig, diff_configs
from dm_jax.model import init_params
from dm_jax.objectives import Objective

ITEMS = ("params", "train", "meta")


CHECKSUMS = "checksums"  # meta key: {item: {array path: CRC-32}}


class CheckpointError(ValueError):
    pass


class CheckpointWriteError(RuntimeError):
    """A checkpoint could not be written (a full disk, a vanished directory); the message names
    the step and the reason. The step's temporary directory has been removed."""


def manager(workdir: str, max_to_keep: int = 3) -> ocp.CheckpointManager:
    return ocp.CheckpointManager(
        os.path.abspath(os.path.join(workdir, "checkpoints")),
        item_names=ITEMS,
        options=ocp.CheckpointManagerOptions(max_to_keep=max_to_keep, create=True, enable_async_checkpointing=False),
    )


def _host(x) -> np.ndarray:
    """A (replicated) array's values on this host; on several hosts, this host's copy."""
    if isinstance(x, jax.Array) and not x.is_fully_addressable:
        x = x.addressable_data(0)
    return np.ascontiguousarray(np.asarray(x))


def checksums(tree) -> dict[str, int]:
    """{array path: CRC-32 of its bytes} for every array of a pytree."""
    leaves = jax.tree_util.tree_leaves_with_path(tree)
    return {jax.tree_util.keystr(path): zlib.crc32(_host(x).tobytes()) for path, x in leaves}


def verify(item: str, tree, meta: dict, where: str) -> None:
    """Raises CheckpointError naming `where` and the first array whose bytes differ from the
    CRC-32 recorded at save; a checkpoint without a record for `item` passes."""
    want = (meta.get(CHECKSUMS) or {}).get(item)
    if want is None:
        return
    got = checksums(tree)
    if set(got) != set(want):
        raise CheckpointError(
            f"checkpoint {where} is damaged: its {item} arrays are not the ones recorded at save "
            f"({len(set(want) - set(got))} missing, {len(set(got) - set(want))} unexpected)"
        )
    bad = [k for k in want if got[k] != want[k]]
    if bad:
        raise CheckpointError(
            f"checkpoint {where} is damaged: {len(bad)} {item} array(s) differ from their checksum at save, "
            f"first {item}{bad[0]}; restore the checkpoint from a copy or resume from an earlier step"
        )


def _remove_temporaries(mgr: ocp.CheckpointManager, step: int, attempts: int = 50) -> None:
    """Removes the step's temporary directories until none is left. On a loaded machine
    tensorstore's own threads can still be writing into one while it is removed (rmtree then
    leaves it, not empty), so the removal is repeated after a short pause."""
    pattern = os.path.join(str(mgr.directory), f"{step}.orbax-checkpoint-tmp*")
    for _ in range(attempts):
        for tmp in glob.glob(pattern):
            shutil.rmtree(tmp, ignore_errors=True)
        time.sleep(0.02)  # a write still in flight shows itself again within this
        if not glob.glob(pattern):
            return


def save(mgr: ocp.CheckpointManager, step: int, params, train_state: dict | None, meta: dict) -> None:
    """One step's items; `train_state` None writes an acting-only checkpoint (params + meta).
    The arrays' checksums go into `meta`. A failed write (a full disk) raises
    CheckpointWriteError after removing the step's temporary directory; the checkpoints
    already there are untouched."""
    sums = {"params": checksums(params)}
    items = dict(params=ocp.args.StandardSave(params))
    if train_state is not None:
        sums["train"] = checksums(train_state)
        items["train"] = ocp.args.StandardSave(train_state)
    items["meta"] = ocp.args.JsonSave(dict(meta, **{CHECKSUMS: sums}))
    with _failed_writes_reported_once():
        try:
            mgr.save(step, args=ocp.args.Composite(**items), force=True)
            mgr.wait_until_finished()
        except Exception as e:  # orbax / tensorstore raise many kinds for a failed write
            _join_orbax_threads()  # they still write (and re-create the temporary directory) after save raised
            _remove_temporaries(mgr, step)
            try:  # on a loaded machine a write can still be in flight: let orbax finish it, then clean again
                mgr.wait_until_finished()
            except Exception:  # noqa: BLE001 -- the same failed write; it is reported below
                pass
            _join_orbax_threads()
            _remove_temporaries(mgr, step)
            raise CheckpointWriteError(
                f"cannot write checkpoint step {step} to {mgr.directory}: {_write_reason(e)}"
            ) from e


def _join_orbax_threads(timeout_s: float = 60.0) -> None:
    """Waits for orbax's background write threads (its private _SignalingThread; with another
    orbax version that has none, nothing to wait for)."""
    import threading

    from orbax.checkpoint._src.futures import future as orbax_future

    cls = getattr(orbax_future, "_SignalingThread", None)
    if cls is None:
        return
    for t in threading.enumerate():
        if isinstance(t, cls) and t is not threading.current_thread():
            t.join(timeout_s)


def _write_reason(e: BaseException) -> str:
    """The operating system's reason for a failed write ("No space left on device"), which
    tensorstore buries in a long message as os_error_code='28'; else the message's start."""
    if isinstance(e, OSError) and e.errno:
        return os.strerror(e.errno)
    code = re.search(r"os_error_code='?(\d+)", str(e))
    return os.strerror(int(code.group(1))) if code else _first_line(e, 200)


class _ClosedLoopReportsDropped:
    """An unraisable-exception hook that drops tensorstore's late "Event loop is closed" reports
    and hands every other report to the hook it replaced."""

    def __init__(self, inner):
        self.inner = inner

    def __call__(self, unraisable) -> None:
        if isinstance(unraisable.exc_value, RuntimeError) and "Event loop is closed" in str(unraisable.exc_value):
            return
        self.inner(unraisable)


@contextlib.contextmanager
def _failed_writes_reported_once():
    """A write that fails (a full disk) makes orbax report it once per array: an absl ERROR log
    with a traceback from each worker thread, an "Event loop is closed" report from each
    tensorstore callback that arrives after orbax closed its event loop, and, when the futures
    are collected, asyncio's "exception was never retrieved" logs -- thousands of lines. The
    caller reports the failure in one line instead, so these are silenced while the save runs,
    and after a failed save the late ones (asyncio's, the closed loop's) stay silenced."""
    absl_log, asyncio_log = logging.getLogger("absl"), logging.getLogger("asyncio")
    levels = absl_log.level, asyncio_log.level
    hook = sys.unraisablehook
    if not isinstance(hook, _ClosedLoopReportsDropped):
        sys.unraisablehook = _ClosedLoopReportsDropped(hook)
    absl_log.setLevel(logging.CRITICAL)
    asyncio_log.setLevel(logging.CRITICAL)
    try:
        yield
    finally:
        absl_log.setLevel(levels[0])
    asyncio_log.setLevel(levels[1])
    sys.unraisablehook = hook


def _first_line(e: BaseException, limit: int = 300) -> str:
    """An exception as one short line: tensorstore's messages run over many lines."""
    text = " ".join(str(e).split()) or type(e).__name__
    return text[:limit] + (" …" if len(text) > limit else "")


# What TensorStore says when a file's bytes no longer decode (a damaged chunk), as opposed to
# a checkpoint of another structure
_UNREADABLE = ("error while reading", "DATA_LOSS", "corrupt")


def restore_error(e: BaseException, where: str, what: str) -> CheckpointError:
    """A failed restore as one line naming the checkpoint: damaged when its bytes did not decode."""
    text = _first_line(e, 400)
    if any(mark.lower() in text.lower() for mark in _UNREADABLE):
        return CheckpointError(f"checkpoint {where} is damaged: its {what} arrays cannot be read: {text}")
    return CheckpointError(
        f"cannot restore {what} from {where} (written by an incompatible version or config?): {text}"
    )


def restore_train(mgr: ocp.CheckpointManager, step: int, abstract_params, abstract_train, meta: dict, where: str):
    """(params, train) of a training checkpoint, verified against the checksums in `meta`."""
    try:
        restored = mgr.restore(
            step,
            args=ocp.args.Composite(
                params=ocp.args.StandardRestore(abstract_params), train=ocp.args.StandardRestore(abstract_train)
            ),
        )
    except Exception as e:
        raise restore_error(e, where, "training") from e
    verify("params", restored["params"], meta, where)
    verify("train", restored["train"], meta, where)
    return restored["params"], restored["train"]


def _resolve(path: str) -> tuple[str, int]:
    """A workdir, its checkpoints/ folder or one step folder -> (checkpoints dir, step)."""
    path = os.path.abspath(path)
    if not os.path.exists(path):
        raise CheckpointError(f"checkpoint path {path} does not exist")
    for cand in (os.path.join(path, "checkpoints"), path):
        if os.path.isdir(cand) and any(n.isdigit() for n in os.listdir(cand)):
            steps = sorted(int(n) for n in os.listdir(cand) if n.isdigit())
            return cand, steps[-1]
    base = os.path.basename(path)
    if base.isdigit():
        return os.path.dirname(path), int(base)
    raise CheckpointError(f"no checkpoint found under {path} (expected <workdir>/checkpoints/<step>/)")


def read_meta(path: str) -> tuple[dict, str, int]:
    ckpt_dir, step = _resolve(path)
    mgr = ocp.CheckpointManager(ckpt_dir, item_names=ITEMS)
    try:
        meta = mgr.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))["meta"]
    except Exception as e:  # orbax raises many kinds here; the user needs the path
        raise CheckpointError(f"cannot read checkpoint metadata at {ckpt_dir}/{step}: {e}") from e
    return meta, ckpt_dir, step


def check_config(expected: ModelConfig, meta: dict, *, ignore: tuple[str, ...] = (), path: str = "") -> None:
    found = ModelConfig.from_dict(meta["model_config"])
    diffs = [d for d in diff_configs(expected, found) if d.split(":")[0] not in ignore]
    if diffs:
        raise CheckpointError(
            f"checkpoint {path} does not match the requested model config; "
            f"differing fields (requested != checkpoint): {'; '.join(diffs)}"
        )


def check_prompt_encoder(expected: dict, meta: dict, *, path: str = "") -> None:
    """The checkpoint's prompt-encoder record must equal `expected` (weights/vocabulary
    hashes, settings); a mismatch names every differing field."""
    from dm_jax.prompts import PromptEncoderError, check_identity

    try:
        check_identity(expected, meta.get("prompt_encoder"), where=f"checkpoint {path}")
    except PromptEncoderError as e:
        raise CheckpointError(str(e)) from None


def load_params(path: str, expected: ModelConfig | None = None) -> tuple[ModelConfig, Any, dict]:
    """Params of the latest (or given) step, verified against the checksums recorded at save,
    and the step's metadata (less the checksums). Checks the config against `expected` if given."""
    meta, ckpt_dir, step = read_meta(path)
    cfg = ModelConfig.from_dict(meta["model_config"])
    if expected is not None:
        check_config(expected, meta, path=f"{ckpt_dir}/{step}")
    abstract = jax.eval_shape(lambda: init_params(cfg, jax.random.PRNGKey(0)))
    mgr = ocp.CheckpointManager(ckpt_dir, item_names=ITEMS)
    try:
        params = mgr.restore(step, args=ocp.args.Composite(params=ocp.args.StandardRestore(abstract)))["params"]
    except Exception as e:
        raise restore_error(e, f"{ckpt_dir}/{step}", "params") from e
    verify("params", params, meta, f"{ckpt_dir}/{step}")
    # the checksums describe the files just read; a save of these params records its own
    return cfg, params, {k: v for k, v in meta.items() if k != CHECKSUMS}


def objective_from_meta(meta: dict, *, path: str = "") -> Objective:
    """The Objective a checkpoint's metadata records (JSON turned the losses into a list)."""
    try:
        d = dict(meta["objective"])
        d["losses"] = tuple(d["losses"])
        return Objective(**d)
    except (KeyError, TypeError) as e:
        raise CheckpointError(f"checkpoint {path or '(metadata)'} records no readable objective: {e}") from None
