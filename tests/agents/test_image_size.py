"""``image_size`` and ``frame_store`` on an agent: training from the frame store is training
from memory, and ``predict`` takes frames of the dataset's size, resized as in training."""

from pathlib import Path

import numpy as np
import pytest
import torch

from agents import CotAgent
from agents.common.resize import resize_frames
from agents.datasets import open_dataset
from agents.datasets.lerobot_writer import write_lerobot

SOURCE = (24, 32)
SIZE = (12, 16)
SETTINGS = dict(
    policy="CnnUnetPolicy",
    policy_kwargs={"preset": "tiny", "obs_encoder_kwargs": {"backbone": "small-cnn",
                                                            "crop_shape": (10, 14)}},
    batch_size=8, n_clusters=4, pca_components=4, seed=0, device="cpu", verbose=0,
    image_size=SIZE,
)  # fmt: skip


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    rng = np.random.default_rng(0)
    episodes = []
    for n in (20, 25):
        obs = {name: rng.integers(0, 256, (n, *SOURCE, 3), dtype=np.uint8)
               for name in ("top", "wrist")}  # fmt: skip
        obs["state"] = rng.normal(size=(n, 2)).astype(np.float32)
        episodes.append(
            {"observations": obs, "actions": rng.normal(size=(n, 2)).astype(np.float32)}
        )
    folder = tmp_path_factory.mktemp("data") / "lerobot"
    return write_lerobot(episodes, folder, fps=10, video_codec=None)


def windows(height: int, width: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(3)
    return {"images/top": rng.integers(0, 256, (3, 2, height, width, 3), dtype=np.uint8),
            "images/wrist": rng.integers(0, 256, (3, 2, height, width, 3), dtype=np.uint8),
            "state": rng.normal(size=(3, 2, 2)).astype(np.float32)}  # fmt: skip


@pytest.fixture(scope="module")
def trained(dataset: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[CotAgent, CotAgent]:
    """The same run with frames in memory and from a frame store."""
    store = tmp_path_factory.mktemp("cache")
    agents = []
    for frame_store in (False, str(store)):
        agent = CotAgent(**SETTINGS, frame_store=frame_store)
        agents.append(agent.learn(open_dataset(dataset), 3, progress_bar=False))
    assert len(list(store.glob("*.npy"))) == 2
    return agents[0], agents[1]


def test_training_on_the_frame_store_is_training_in_memory(trained):
    memory, stored = trained
    assert memory.obs_shapes == stored.obs_shapes
    assert memory.obs_shapes["images/top"] == (*SIZE, 3)
    np.testing.assert_array_equal(memory.image_pca.components_, stored.image_pca.components_)
    np.testing.assert_array_equal(memory.discretizer.centroids_, stored.discretizer.centroids_)
    for (name, a), b in zip(memory.policy.state_dict().items(),
                            stored.policy.state_dict().values(), strict=True):  # fmt: skip
        assert torch.equal(a, b), f"{name} differs: the batches were not the same"


def test_predict_resizes_frames_of_the_dataset_size(trained, tmp_path: Path):
    agent = trained[0]
    agent.fast_predict = False  # the eager sampler: no graph to build for this check
    assert agent.resized_from == {"images/top": (*SOURCE, 3), "images/wrist": (*SOURCE, 3)}
    full = windows(*SOURCE)
    small = {k: resize_frames(v, SIZE) if k != "state" else v for k, v in full.items()}
    chunks = agent.predict_chunks(full, deterministic=True)
    np.testing.assert_array_equal(chunks, agent.predict_chunks(small, deterministic=True))
    with pytest.raises(ValueError, match=r"\(20, 30, 3\).*trained on \(12, 16, 3\).*\(24, 32, 3\)"):
        agent.predict_chunks(windows(20, 30))
    agent.save(tmp_path / "agent.zip")
    loaded = CotAgent.load(tmp_path / "agent.zip", device="cpu")
    loaded.fast_predict = False
    assert loaded.resized_from == agent.resized_from and loaded.config.image_size == SIZE
    np.testing.assert_array_equal(loaded.predict_chunks(full, deterministic=True), chunks)
    with pytest.raises(ValueError, match="image_size"):
        CotAgent.load(tmp_path / "agent.zip", device="cpu", image_size=8)


def test_bad_settings_are_refused():
    with pytest.raises(ValueError, match=r"image_size must be an int >= 1 or a pair.*\(96, 0\)"):
        CotAgent(image_size=(96, 0))
    with pytest.raises(ValueError, match=r"image_size\['top'\] must be"):
        CotAgent(image_size={"top": "96"})
    with pytest.raises(ValueError, match="frame_store must be True, False or a cache folder"):
        CotAgent(frame_store=3)


def test_pca_frames_are_the_cameras_side_by_side():
    """COT's PCA input, filled a slice at a time, is every camera's normalised frames."""
    from agents.common.normalize import normalize_image
    from agents.cot_agent import _image_frames
    from agents.data import Demonstrations, WindowDataset

    rng = np.random.default_rng(0)
    n = 600  # more rows than one slice
    cameras = {"a": rng.integers(0, 256, (n, 6, 5, 3), np.uint8),
               "b": rng.integers(0, 256, (n, 4, 4, 1), np.uint8)}  # fmt: skip
    demos = Demonstrations({**cameras, "s": rng.normal(size=(n, 2))}, np.zeros((n, 2), np.float32),
                           np.array([n]))  # fmt: skip
    windows = WindowDataset(demos, 16, 2, 8)
    rows = rng.permutation(n)[:550]
    expected = np.concatenate([normalize_image(v[rows]).reshape(550, -1) for v in cameras.values()],
                              axis=1)  # fmt: skip
    np.testing.assert_array_equal(_image_frames(windows, rows), expected)
