"""Small datasets written exactly as each ecosystem lays them out, for the reader tests.

These builders use pyarrow, h5py, zarr and PyAV directly (never the readers or the writer
under test), following what each ecosystem's own code writes:
LeRobot's ``LeRobotDataset`` (v3.0: episodes sharing one parquet and one mp4 per camera;
v2.1: one of each per episode), robomimic's ``dataset_states_to_obs.py`` and Diffusion
Policy's ``ReplayBuffer`` (push-T: ``img``, ``state``, ``keypoint``, ``action``,
``n_contacts`` and ``meta/episode_ends``).
"""

from __future__ import annotations

import io
import json
from fractions import Fraction
from pathlib import Path
from typing import Any

import av
import h5py
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import zarr
from PIL import Image


def episodes(
    lengths: list[int], size: int = 16, state_dim: int = 2, act_dim: int = 2, seed: int = 0
) -> list[dict[str, np.ndarray]]:
    """Episodes keyed ``image``, ``state``, ``action``. Frame ``k`` of the whole set (counting
    across episodes) is a soft gradient around the level ``30 + 8 k`` (mod 200): video codecs
    keep such frames close, and a frame's mean says which one it is."""
    rng = np.random.default_rng(seed)
    ramp = 12 * np.linspace(-1, 1, size)
    gradient = ramp[:, None, None] + ramp[None, :, None] * np.array([1.0, 0.5, -0.5])
    out, k = [], 0
    for length in lengths:
        levels = 30 + (8 * np.arange(k, k + length)) % 200
        k += length
        image = levels[:, None, None, None] + gradient[None]
        out.append({
            "image": image.round().astype(np.uint8),
            "state": rng.uniform(0, 512, (length, state_dim)).astype(np.float32),
            "action": rng.uniform(0, 512, (length, act_dim)).astype(np.float32),
        })  # fmt: skip
    return out


def encode_mp4(path: Path, frames: np.ndarray, fps: int, codec: str) -> None:
    """frames (N, H, W, 3) uint8 -> mp4, frame i at i / fps, keyframe every 2 (LeRobot's)."""
    encoder = {"av1": "libsvtav1", "h264": "libx264"}[codec]
    path.parent.mkdir(parents=True, exist_ok=True)
    with av.open(str(path), "w") as container:
        stream = container.add_stream(encoder, rate=Fraction(fps))
        stream.height, stream.width = frames.shape[1:3]
        stream.pix_fmt = "yuv420p"
        stream.options = {"g": "2", "crf": "30"}
        for i, image in enumerate(frames):
            frame = av.VideoFrame.from_ndarray(image, format="rgb24")
            frame.pts = i
            container.mux(stream.encode(frame))
        container.mux(stream.encode())


def _list_column(values: np.ndarray) -> pa.Array:
    return pa.FixedSizeListArray.from_arrays(pa.array(values.ravel()), values.shape[1])


def _features(eps: list[dict[str, np.ndarray]], fps: int, codec: str | None,
              image_key: str) -> dict[str, Any]:  # fmt: skip
    size = eps[0]["image"].shape[1:]
    features: dict[str, Any] = {}
    if codec is None:
        features[image_key] = {"dtype": "image", "shape": list(size),
                               "names": ["height", "width", "channel"]}  # fmt: skip
    else:
        features[image_key] = {
            "dtype": "video", "shape": list(size), "names": ["height", "width", "channel"],
            "info": {"video.height": size[0], "video.width": size[1], "video.codec": codec,
                     "video.pix_fmt": "yuv420p", "video.is_depth_map": False,
                     "video.fps": fps, "video.channels": 3, "has_audio": False},
        }  # fmt: skip
    dims = {"observation.state": eps[0]["state"].shape[1], "action": eps[0]["action"].shape[1]}
    for key, dim in dims.items():
        features[key] = {"dtype": "float32", "shape": [dim],
                         "names": {"motors": [f"motor_{i}" for i in range(dim)]}}  # fmt: skip
    for key, dtype in [
        ("episode_index", "int64"),
        ("frame_index", "int64"),
        ("timestamp", "float32"),
        ("next.reward", "float32"),
        ("next.done", "bool"),
        ("index", "int64"),
        ("task_index", "int64"),
    ]:
        features[key] = {"dtype": dtype, "shape": [1], "names": None}  # fmt: skip
    return features


def _frame_table(eps: list[dict[str, np.ndarray]], fps: int, first: int, offset: int,
                 image_key: str | None) -> pa.Table:  # fmt: skip
    """Frame rows of ``eps`` (episode indices from ``first``, global index from ``offset``)."""
    state = np.concatenate([e["state"] for e in eps])
    action = np.concatenate([e["action"] for e in eps])
    lengths = [len(e["action"]) for e in eps]
    columns: dict[str, Any] = {}
    if image_key is not None:  # LeRobot's image dtype: a struct of PNG bytes and a path
        pngs = []
        for e in eps:
            for image in e["image"]:
                buffer = io.BytesIO()
                Image.fromarray(image).save(buffer, format="PNG")
                pngs.append({"bytes": buffer.getvalue(), "path": None})
        columns[image_key] = pa.array(
            pngs, pa.struct([("bytes", pa.binary()), ("path", pa.string())])
        )
    columns |= {
        "observation.state": _list_column(state),
        "action": _list_column(action),
        "episode_index": np.repeat(np.arange(first, first + len(eps)), lengths),
        "frame_index": np.concatenate([np.arange(n) for n in lengths]),
        "timestamp": np.concatenate([np.arange(n) / fps for n in lengths]).astype(np.float32),
        "next.reward": np.zeros(len(state), np.float32),
        "next.done": np.concatenate([np.arange(n) == n - 1 for n in lengths]),
        "index": np.arange(offset, offset + len(state)),
        "task_index": np.zeros(len(state), np.int64),
    }
    return pa.table(columns)


def write_lerobot_v3(root: Path, eps: list[dict[str, np.ndarray]], fps: int = 10,
                     codec: str | None = "av1", image_key: str = "observation.image",
                     episodes_per_file: int = 2) -> Path:  # fmt: skip
    """LeRobot v3.0: ``episodes_per_file`` episodes share each data parquet and each mp4
    (chunk-000/file-00k), the episode table says where each one is."""
    rows, index = [], 0
    for file_index, first in enumerate(range(0, len(eps), episodes_per_file)):
        group = eps[first : first + episodes_per_file]
        table = _frame_table(group, fps, first, index, image_key if codec is None else None)
        data = root / f"data/chunk-000/file-{file_index:03d}.parquet"
        data.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(table, data)
        if codec is not None:
            video = root / f"videos/{image_key}/chunk-000/file-{file_index:03d}.mp4"
            encode_mp4(video, np.concatenate([e["image"] for e in group]), fps, codec)
        start = 0.0
        for k, e in enumerate(group):
            n = len(e["action"])
            row = {
                "episode_index": first + k, "tasks": ["Push the T-shaped block onto the T."],
                "length": n, "data/chunk_index": 0, "data/file_index": file_index,
                "dataset_from_index": index, "dataset_to_index": index + n,
            }  # fmt: skip
            if codec is not None:
                row |= {f"videos/{image_key}/chunk_index": 0,
                        f"videos/{image_key}/file_index": file_index,
                        f"videos/{image_key}/from_timestamp": start,
                        f"videos/{image_key}/to_timestamp": start + n / fps}  # fmt: skip
            row |= {"stats/action/min": e["action"].min(0).tolist(),
                    "stats/action/max": e["action"].max(0).tolist(),
                    "meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0}  # fmt: skip
            rows.append(row)
            start += n / fps
            index += n
    (root / "meta/episodes/chunk-000").mkdir(parents=True, exist_ok=True)
    pq.write_table(pa.Table.from_pylist(rows), root / "meta/episodes/chunk-000/file-000.parquet")
    pq.write_table(pa.table({"task_index": [0], "task": [rows[0]["tasks"][0]]}),
                   root / "meta/tasks.parquet")  # fmt: skip
    info = {
        "codebase_version": "v3.0", "robot_type": None, "total_episodes": len(eps),
        "total_frames": index, "total_tasks": 1, "chunks_size": 1000,
        "data_files_size_in_mb": 100, "video_files_size_in_mb": 500, "fps": fps,
        "splits": {"train": f"0:{len(eps)}"},
        "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
        "video_path": "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
        if codec is not None else None,
        "features": _features(eps, fps, codec, image_key),
    }  # fmt: skip
    (root / "meta/info.json").write_text(json.dumps(info, indent=4))
    (root / "meta/stats.json").write_text("{}")
    return root


def write_lerobot_v21(
    root: Path, eps: list[dict[str, np.ndarray]], fps: int = 10, codec: str = "h264",
    image_key: str = "observation.image",
) -> Path:  # fmt: skip
    """LeRobot v2.1: one parquet and one mp4 per episode, ``meta/episodes.jsonl``."""
    index = 0
    lines = []
    for i, e in enumerate(eps):
        n = len(e["action"])
        data = root / f"data/chunk-000/episode_{i:06d}.parquet"
        data.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(_frame_table([e], fps, i, index, None), data)
        encode_mp4(root / f"videos/chunk-000/{image_key}/episode_{i:06d}.mp4", e["image"],
                   fps, codec)  # fmt: skip
        lines.append(json.dumps({"episode_index": i, "tasks": ["push"], "length": n}))
        index += n
    (root / "meta").mkdir(parents=True, exist_ok=True)
    (root / "meta/episodes.jsonl").write_text("\n".join(lines) + "\n")
    (root / "meta/tasks.jsonl").write_text(json.dumps({"task_index": 0, "task": "push"}) + "\n")
    info = {
        "codebase_version": "v2.1", "robot_type": None, "total_episodes": len(eps),
        "total_frames": index, "total_tasks": 1, "total_videos": len(eps), "total_chunks": 1,
        "chunks_size": 1000, "fps": fps, "splits": {"train": f"0:{len(eps)}"},
        "data_path": "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
        "video_path": (
            "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4"
        ),
        "features": _features(eps, fps, codec, image_key),
    }  # fmt: skip
    (root / "meta/info.json").write_text(json.dumps(info, indent=4))
    return root


ENV_ARGS = {
    "env_name": "Lift",
    "type": 1,
    "env_kwargs": {"robots": ["Panda"], "control_freq": 20, "has_renderer": False},
}


def write_robomimic(path: Path, eps: list[dict[str, np.ndarray]],
                    masks: dict[str, list[int]] | None = None) -> Path:  # fmt: skip
    """robomimic: data/demo_<i>/{actions, obs/<key>, next_obs, rewards, dones, states},
    data.attrs total / env_args (JSON), mask/<filter> lists of demo names as bytes."""
    with h5py.File(path, "w") as file:
        data = file.create_group("data")
        total = 0
        for i, e in enumerate(eps):
            demo = data.create_group(f"demo_{i}")
            n = len(e["action"])
            demo.attrs["num_samples"] = n
            demo.create_dataset("actions", data=e["action"].astype(np.float64))
            demo.create_dataset("rewards", data=np.zeros(n))
            demo.create_dataset("dones", data=(np.arange(n) == n - 1).astype(np.int64))
            demo.create_dataset("states", data=np.zeros((n, 7)))
            for group in ("obs", "next_obs"):
                obs = demo.create_group(group)
                obs.create_dataset("agentview_image", data=e["image"])
                obs.create_dataset("robot0_eef_pos", data=e["state"].astype(np.float64))
            total += n
        data.attrs["total"] = total
        data.attrs["env_args"] = json.dumps(ENV_ARGS)
        for name, demos in (masks or {}).items():
            file.create_dataset(
                f"mask/{name}", data=np.array([f"demo_{i}".encode() for i in demos])
            )
    return path


def write_dp_pusht_zarr(path: Path, eps: list[dict[str, np.ndarray]], zarr_format: int = 2,
                        jpeg2k: bool = False) -> Path:  # fmt: skip
    """Diffusion Policy's push-T replay buffer: data/img float32 (0..255), state (agent xy,
    block xy, angle), keypoint (9, 2), action, n_contacts; meta/episode_ends int64.

    ``jpeg2k``: ``img`` as its image-dataset caches store camera frames, uint8 one frame a
    chunk compressed with imagecodecs' ``Jpeg2k(level=50)`` (zarr format 2)."""
    lengths = [len(e["action"]) for e in eps]
    rng = np.random.default_rng(1)
    n = sum(lengths)
    arrays = {
        "img": np.concatenate([e["image"] for e in eps]).astype(np.float32),
        "state": np.concatenate([e["state"] for e in eps]).astype(np.float32),
        "keypoint": rng.uniform(0, 512, (n, 9, 2)).astype(np.float32),
        "action": np.concatenate([e["action"] for e in eps]).astype(np.float32),
        "n_contacts": np.zeros((n, 1), np.float32),
    }
    # Diffusion Policy's image-dataset caches are zipped stores (``*.zarr.zip``).
    store = zarr.storage.ZipStore(path, mode="w") if path.name.endswith(".zip") else str(path)
    root = zarr.open_group(store, mode="w", zarr_format=zarr_format)
    data = root.create_group("data")
    for key, value in arrays.items():
        chunks, codec = (min(n, 100), *value.shape[1:]), {}
        if jpeg2k and key == "img":
            from imagecodecs.numcodecs import Jpeg2k

            value = value.astype(np.uint8)
            chunks, codec = (1, *value.shape[1:]), {"compressors": Jpeg2k(level=50)}
        array = data.create_array(key, shape=value.shape, dtype=value.dtype, chunks=chunks,
                                  **codec)  # fmt: skip
        array[:] = value
    meta = root.create_group("meta")
    ends = meta.create_array("episode_ends", shape=(len(eps),), dtype=np.int64)
    ends[:] = np.cumsum(lengths)
    if not isinstance(store, str):
        store.close()
    return path
