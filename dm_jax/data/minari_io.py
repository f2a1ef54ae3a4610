"""Minari datasets from the project's episode datasets, and back (docs/ecosystem.md, Minari).

    from dm_jax.data.minari_io import export_minari, import_minari

    export_minari("data/mw-tiny", "dualmind/metaworld-tiny-v0")   # under $MINARI_DATASETS_PATH
    minari.load_dataset("dualmind/metaworld-tiny-v0")
    import_minari("dualmind/metaworld-tiny-v0", "data/mw-back")

What an exported episode holds (one Minari episode per stored episode, in id order):
  observations  L + 1 steps. A Dict of the domain's own parts: "state" (Meta-World's 39-d
                vector; the maze has none), "image" (the frames, uint8 [H, W, 3]; in
                Minari's JPEG encoding, the stored JPEG bytes unchanged) and
                "goal_image" (the episode's prompt image, the maze's goal view, repeated at
                every step as Habitat's imagegoal sensor is; PNG in the JPEG encoding). The collectors store o_t with
                the a_t taken from it and not the observation after the last action, so the
                last observation repeats o_{L-1} (the metadata says so).
  actions       Meta-World's 4-d action in [-1, 1]; the maze's Discrete(4) action.
  rewards       as stored; terminations: True at the last step of an episode that ended
                at its first success (every collected episode does), truncations: True at
                the last step of one that did not.
  infos         "success" and "timestep", L + 1 entries (the first is the reset's).
  metadata      per episode: task, prompt_text, seed, return and the free-form `extra`
                (JSON); per dataset, under "dualmind": the domain, the prompt of every task,
                the frame format, the source directory and the final-observation note.
"""

from __future__ import annotations

import contextlib
import json
import os
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np

from cmdline.progress import progress_bar
from dm_jax.data.episodes import DOMAINS, DatasetError, DatasetWriter, Episode, EpisodeDataset
from dm_jax.tokenize import NUM_HABITAT_ACTIONS, STATE_DIM, habitat_action, metaworld_action, metaworld_from_action

# The width of each domain's own observation vector inside the stored 44 (the rest is padding)
STATE_WIDTH = {"metaworld": 39, "maze": 0}
METAWORLD_ACTION_DIM = 4  # the shared action vector's dims 1..4 (tokenize.metaworld_action)
METADATA_KEY = "dualmind"
FINAL_OBSERVATION = (
    "the last observation of every episode repeats the one before it: the collector stores "
    "o_t with a_t, not the observation after the last action"
)
EPISODES_PER_WRITE = 32  # Minari appends buffers in chunks: a dataset of image episodes never sits whole in memory


def _minari():
    try:
        import minari
    except ImportError as e:  # an optional dependency
        raise ImportError("the Minari export needs minari and h5py (pip install minari==0.5.4 h5py==3.16.0)") from e
    return minari


def _spaces(ds: EpisodeDataset, has_goal: bool):
    from gymnasium import spaces

    parts = {}
    width = STATE_WIDTH[ds.domain]
    if width:
        parts["state"] = spaces.Box(-np.inf, np.inf, (width,), np.float32)
    if ds.has_frames:
        h, w = ds.frame_size
        parts["image"] = spaces.Box(0, 255, (h, w, 3), np.uint8)
    if has_goal:
        shape = tuple(ds.meta(0)["prompt_image"])
        parts["goal_image"] = spaces.Box(0, 255, shape, np.uint8)
    if not parts:
        raise DatasetError(f"{ds.root}: a {ds.domain} dataset without frames has no observation to export")
    if ds.domain == "maze":
        action = spaces.Discrete(NUM_HABITAT_ACTIONS)
    else:
        action = spaces.Box(-1.0, 1.0, (METAWORLD_ACTION_DIM,), np.float32)
    return spaces.Dict(parts), action


def _goal_shapes(ds: EpisodeDataset) -> set:
    return {None if m is None else tuple(m) for m in ds.column("prompt_image")}


def _with_final(x: np.ndarray) -> np.ndarray:
    """x [L, ...] -> [L + 1, ...]: the last entry repeated (see FINAL_OBSERVATION)."""
    return np.concatenate([x, x[-1:]], axis=0)


def episode_buffer(ep: Episode, ds: EpisodeDataset, has_goal: bool, encoded: tuple[str, ...] = ()):
    """One stored episode as a Minari EpisodeBuffer (see the module doc); the observations
    named in `encoded` are left out (`_write_encoded` writes them)."""
    from minari.data_collector import EpisodeBuffer

    n = len(ep)
    obs = {}
    width = STATE_WIDTH[ep.domain]
    if width:
        obs["state"] = _with_final(ep.state[:, :width])
    if ds.has_frames and "image" not in encoded:
        obs["image"] = _with_final(ep.frames)
    if has_goal and "goal_image" not in encoded:
        obs["goal_image"] = np.repeat(ep.prompt_image[None], n + 1, axis=0)
    if ep.domain == "maze":
        actions = np.rint(ep.action[:, 0] * 5.0).astype(np.int64)  # tokenize.habitat_action's a / 5
    else:
        actions = metaworld_from_action(ep.action).astype(np.float32)
    end = np.zeros(n, bool)
    terminations, truncations = end.copy(), end.copy()
    terminations[-1], truncations[-1] = bool(ep.success[-1]), not bool(ep.success[-1])
    infos = {
        "success": np.concatenate([[False], ep.success]),
        "timestep": np.concatenate([[0], ep.timestep]).astype(np.int32),
    }
    return EpisodeBuffer(
        seed=ep.seed,
        observations=obs,
        actions=actions,
        rewards=ep.reward.astype(np.float64),
        terminations=terminations,
        truncations=truncations,
        infos=infos,
    )


def _episode_metadata(meta: dict) -> dict:
    """Per-episode Minari metadata (HDF5 attributes: no None values, `extra` as JSON)."""
    out = {"task": meta["task"], "return": float(meta["return"]), "extra": json.dumps(meta["extra"], sort_keys=True)}
    if meta.get("prompt_text") is not None:
        out["prompt_text"] = meta["prompt_text"]
    return out


# --- image observations as encoded bytes ---------------------------------------------------
# With Minari's JPEG encoding on, its HDF5 storage holds each image observation (a Box space
# of uint8 [H, W, 3] in 0..255, at least 32 x 32: minari's is_image_space) as one uint8 array
# of encoded bytes per step (episode_<i>/observations/<key>, variable length), which its
# reader opens with PIL, whatever the format. Minari would encode the pixels again (JPEG at
# PIL's quality 75); these leaves are written here instead: a frame's stored JPEG bytes,
# passed through, and the goal image as PNG (lossless). A plain h5py reader decodes a step
# with cv2.imdecode(f["episode_0/observations/image"][t], cv2.IMREAD_COLOR) (BGR) or
# PIL.Image.open(io.BytesIO(...)) (RGB).


def _encoded_keys(obs_space) -> tuple[str, ...]:
    """The observations Minari's JPEG encoding stores as encoded bytes."""
    from minari.dataset.minari_storage import is_image_space

    return tuple(k for k, sp in obs_space.spaces.items() if k in ("image", "goal_image") and is_image_space(sp))


def _hdf5_path(storage) -> Path:
    return Path(storage._file_path)  # HDF5Storage's data file (minari 0.5.4, as pinned)


def _png(image: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
    if not ok:
        raise ValueError("OpenCV failed to encode a goal image as PNG")
    return buf.tobytes()


def _write_encoded(storage, ds: EpisodeDataset, episodes: range, keys: tuple[str, ...]) -> None:
    """The `keys` observations of Minari episodes `episodes` (= the dataset's episode ids),
    L + 1 steps each: the frames' stored bytes, the goal image's PNG at every step."""
    import h5py

    vlen = h5py.vlen_dtype(np.uint8)
    with h5py.File(_hdf5_path(storage), "a") as f:
        for i in episodes:
            group = f[f"episode_{i}/observations"]
            for key in keys:
                if key == "image":
                    blobs = ds.frame_bytes(i)
                    blobs.append(blobs[-1])  # the repeated final observation (FINAL_OBSERVATION)
                else:
                    blobs = [_png(ds.prompt_image(i))] * (int(ds.lengths[i]) + 1)
                data = np.empty(len(blobs), object)
                data[:] = [np.frombuffer(b, np.uint8) for b in blobs]
                group.create_dataset(key, data=data, dtype=vlen)


def _stored_frames(f, episode_id: int) -> list[bytes]:
    """An episode's encoded frames as Minari stores them (bar the repeated final one)."""
    return [bytes(b) for b in f[f"episode_{episode_id}/observations/image"][()]][:-1]


def _chunks(n: int, size: int) -> Iterator[range]:
    for start in range(0, n, size):
        yield range(start, min(n, start + size))


def export_minari(
    dataset_dir,
    dataset_id: str,
    *,
    jpeg_images: bool = True,
    author: str | None = None,
    author_email: str | None = None,
    description: str | None = None,
    algorithm_name: str | None = None,
    code_permalink: str | None = None,
    progress: bool = True,
    env_spec=None,
):
    """Writes the episode dataset at `dataset_dir` as the Minari dataset `dataset_id`
    (namespace/name-vN) under Minari's datasets path ($MINARI_DATASETS_PATH, else
    ~/.minari/datasets) and returns it (a minari.MinariDataset). `jpeg_images` (a dataset
    of JPEG frames): Minari's JPEG encoding of image observations, holding the frames' stored
    bytes unchanged and the goal images as PNG, so nothing is encoded again; False stores the
    decoded pixels. A dataset of raw frames is stored raw. `env_spec(dataset)`: the Gymnasium
    spec of the env the episodes come from, recorded for Minari's `recover_environment()`
    (envs.gym_envs.dataset_env_spec; None records none)."""
    minari = _minari()
    ds = EpisodeDataset(dataset_dir)
    if len(ds) == 0:
        raise DatasetError(f"{dataset_dir}: the dataset has no episodes to export")
    goals = _goal_shapes(ds)
    if len(goals) > 1:
        raise DatasetError(f"{dataset_dir}: episodes differ in their prompt image (shapes {sorted(map(str, goals))})")
    has_goal = goals != {None}
    obs_space, action_space = _spaces(ds, has_goal)
    jpeg = jpeg_images and ds.image_format == "jpeg"
    encoded = _encoded_keys(obs_space) if jpeg else ()
    tasks = {}
    for m in (ds.meta(i) for i in range(len(ds))):
        tasks.setdefault(m["task"], m["prompt_text"])
    created = None
    with progress_bar(len(ds), desc=f"Minari export {dataset_id}", enabled=progress) as bar:
        for chunk in _chunks(len(ds), EPISODES_PER_WRITE):
            buffers = [
                episode_buffer(ds.episode(i, frames="image" not in encoded), ds, has_goal, encoded) for i in chunk
            ]
            if created is None:
                created = minari.create_dataset_from_buffers(
                    dataset_id,
                    buffers,
                    observation_space=obs_space,
                    action_space=action_space,
                    author=author,
                    author_email=author_email,
                    description=description
                    or f"{len(ds)} {ds.domain} episodes exported from a dualmind-jax episode dataset",
                    algorithm_name=algorithm_name,
                    code_permalink=code_permalink,
                    data_format="hdf5",
                    jpeg_encoding=jpeg,
                )
            else:
                created.update_dataset_from_buffer(buffers)
            _write_encoded(created.storage, ds, chunk, encoded)
            bar.update(len(chunk))
    storage = created.storage
    storage.update_episode_metadata([_episode_metadata(ds.meta(i)) for i in range(len(ds))], range(len(ds)))
    info = {
        "domain": ds.domain,
        "tasks": tasks,
        "frames": None if not ds.has_frames else {"height": ds.frame_size[0], "width": ds.frame_size[1]},
        "source": str(Path(dataset_dir).resolve()),
        "final_observation": FINAL_OBSERVATION,
    }
    spec = env_spec(ds) if env_spec is not None else None
    # recorded here rather than passed to Minari, which would build the env (a maze of many
    # scenes takes minutes) only to read spaces the export already has
    storage.update_metadata({METADATA_KEY: info, **({"env_spec": spec.to_json()} if spec is not None else {})})
    return minari.load_dataset(dataset_id)


def _infer_domain(action_space) -> str:
    from gymnasium import spaces

    if isinstance(action_space, spaces.Discrete) and action_space.n == NUM_HABITAT_ACTIONS:
        return "maze"
    if isinstance(action_space, spaces.Box) and action_space.shape in ((4,), (3,), (2,), (1,)):
        return "metaworld"
    raise DatasetError(
        f"cannot map the action space {action_space} onto a domain: the maze takes Discrete(4), "
        "Meta-World's layout a Box of at most 4 dims (pass domain=...)"
    )


def _split_observations(obs) -> tuple[np.ndarray | None, np.ndarray | None, np.ndarray | None]:
    """(state, frames, goal image) of an episode's observations, the final one dropped."""
    if isinstance(obs, dict):
        state = obs.get("state")
        frames = obs.get("image")
        goal = obs.get("goal_image")
        return (
            None if state is None else np.asarray(state)[:-1],
            None if frames is None else np.asarray(frames)[:-1],
            None if goal is None else np.asarray(goal)[0],
        )
    return np.asarray(obs)[:-1], None, None


@contextlib.contextmanager
def _reading(ds):
    """h5py's OSError for a truncated or damaged file (a traceback of h5py frames) as one
    DatasetError naming the file."""
    try:
        yield
    except OSError as e:
        path = getattr(ds.storage, "_file_path", ds.spec.data_path)  # HDF5Storage's data file
        raise DatasetError(f"{path}: cannot read the Minari data ({e}); copy or export it again") from None


def _episodes(ds) -> Iterator:
    """ds.iterate_episodes(), each read under `_reading` (and nothing else: a write error of
    the import's own output is not Minari's)."""
    episodes = iter(ds.iterate_episodes())
    while True:
        with _reading(ds):
            ep = next(episodes, None)
        if ep is None:
            return
        yield ep


def import_minari(
    dataset_id: str,
    out,
    *,
    domain: str | None = None,
    task: str | None = None,
    prompt_text: str | None = None,
    image_format: str | None = None,
    progress: bool = True,
) -> EpisodeDataset:
    """Writes the local Minari dataset `dataset_id` as an episode dataset at `out` and returns
    its reader. A dataset this module exported comes back as it was, frames and goal images
    bit for bit. Another Minari dataset needs a vector (or Dict "state"/"image")
    observation of at most 44 dims and Discrete(4) or a Box of at most 4 dims as its action;
    `domain`, `task` and `prompt_text` fill what its metadata does not say (the task default:
    the dataset's name); success is read from infos["success"], else from terminations.
    `image_format` None stores frames as the Minari dataset does: its JPEG-encoded frames as
    "jpeg", their bytes passed through unchanged (so a round trip of an export is bit-exact),
    raw pixels as "raw"; "jpeg" or "raw" converts where they differ."""
    import h5py

    minari = _minari()
    ds = minari.load_dataset(dataset_id)
    dict_obs = hasattr(ds.observation_space, "spaces")
    stored = _encoded_keys(ds.observation_space) if ds.storage.jpeg_encoding and dict_obs else ()
    image_format = image_format or ("jpeg" if "image" in stored else "raw")
    pass_through = "image" in stored and image_format == "jpeg"
    ours = ds.storage.metadata.get(METADATA_KEY) or {}
    domain = domain or ours.get("domain") or _infer_domain(ds.action_space)
    if domain not in DOMAINS:
        raise ValueError(f"domain must be one of {', '.join(DOMAINS)}, got {domain!r}")
    default_task = task or ds.spec.dataset_name
    prompts = ours.get("tasks", {})
    with _reading(ds):
        metas = list(ds.storage.get_episode_metadata(range(ds.total_episodes)))
    if os.path.exists(os.path.join(out, "dataset.json")):
        raise DatasetError(f"{out}: already holds an episode dataset; import into a new directory")
    with contextlib.ExitStack() as stack:
        data_file = None
        if pass_through:  # the frames' encoded bytes are read from the file as they are
            with _reading(ds):
                data_file = stack.enter_context(h5py.File(_hdf5_path(ds.storage), "r"))
        writer = stack.enter_context(DatasetWriter(out, image_format=image_format))
        bar = stack.enter_context(progress_bar(ds.total_episodes, desc=f"Minari import {dataset_id}", enabled=progress))
        for ep, meta in zip(_episodes(ds), metas):
            state, frames, goal = _split_observations(ep.observations)
            n = len(ep.rewards)
            if n < 1:
                continue
            if state is None:
                state = np.zeros((n, STATE_DIM), np.float32)
            if state.ndim != 2 or state.shape[1] > STATE_DIM:
                raise DatasetError(
                    f"{dataset_id}: observations of shape {state.shape[1:]} do not fit the {STATE_DIM}-d state"
                )
            actions = np.asarray(ep.actions)
            if domain == "maze":
                action = habitat_action(actions.astype(np.int64).reshape(n))
            else:
                a4 = np.zeros((n, METAWORLD_ACTION_DIM), np.float32)
                a4[:, : actions.reshape(n, -1).shape[1]] = actions.reshape(n, -1)
                action = metaworld_action(a4)
            infos = ep.infos or {}
            success = np.asarray(infos["success"])[1:] if "success" in infos else np.asarray(ep.terminations)
            name = meta.get("task", default_task)
            with _reading(ds):
                frame_bytes = _stored_frames(data_file, ep.id) if pass_through else None
            writer.append(
                Episode(
                    task=name,
                    domain=domain,
                    state=state.astype(np.float32),
                    action=action,
                    reward=np.asarray(ep.rewards, np.float32),
                    success=success.astype(bool),
                    timestep=np.asarray(infos["timestep"])[1:] if "timestep" in infos else None,
                    frames=frames,
                    prompt_text=meta.get("prompt_text", prompts.get(name, prompt_text)),
                    prompt_image=goal,
                    seed=int(meta.get("seed", ep.id)),
                    return_=meta.get("return"),
                    extra=json.loads(meta["extra"]) if "extra" in meta else {"minari_id": dataset_id},
                ),
                encoded_frames=frame_bytes,
            )
            bar.update(1)
    return EpisodeDataset(out)
